#!/usr/bin/env python3
"""Independent CANopen peer for tests/hil/peer.rs, built on the Python
`canopen` package (not written here), on a SocketCAN interface.

  canopen_peer.py master IFACE EDS   Python master against proxgrip's simulated drive
  canopen_peer.py drive  IFACE EDS   Python CiA 402 slave (LocalNode + a small 402
                                     state machine) against proxgrip's master

Exit status 0 when every check passed; each check prints one line.
Timeouts are generous: Python reacts tens of ms late in the QEMU guest.
"""
import struct
import sys
import threading
import time

import canopen
from canopen.sdo.exceptions import SdoAbortedError

NODE = 5


def check(cond, what):
    print(("ok   " if cond else "FAIL ") + what, flush=True)
    if not cond:
        sys.exit(1)


def power_state(sw):
    if sw & 0x4F == 0x40:
        return "SOD"
    if sw & 0x4F == 0x08:
        return "FAULT"
    return {0x21: "RTSO", 0x23: "SO", 0x27: "OE", 0x07: "QSA"}.get(sw & 0x6F, "?%04x" % sw)


def master(iface, eds):
    net = canopen.Network()
    net.connect(interface="socketcan", channel=iface)
    node = canopen.RemoteNode(NODE, eds)
    net.add_node(node)
    node.sdo.RESPONSE_TIMEOUT = 2.0
    # Listen for the boot-up before asking for it: canopen's
    # wait_for_bootup() only sees a boot-up that arrives after it starts
    # waiting, and the simulated drive answers within a millisecond.
    booted = threading.Event()

    def on_bootup(can_id, data, timestamp):
        if len(data) == 1 and data[0] == 0:
            booted.set()

    net.subscribe(0x700 + NODE, on_bootup)
    node.nmt.send_command(0x82)
    check(booted.wait(10), "boot-up after NMT reset communication")
    net.unsubscribe(0x700 + NODE, on_bootup)
    check(node.sdo[0x1000].raw & 0xFFFF == 402, "0x1000 device type is CiA 402")
    check(node.sdo[0x1008].raw == "proxgrip-sim-402", "0x1008 by segmented upload")
    node.sdo[0x6060].raw = 10
    check(node.sdo[0x6061].raw == 10, "0x6060 = 10 shows in 0x6061")
    try:
        node.sdo[0x6041].raw = 1
        check(False, "write to read-only 0x6041 aborted")
    except SdoAbortedError as e:
        check(e.code == 0x06010002, "write to read-only 0x6041 aborted with 0x06010002 (got %08x)" % e.code)
    try:
        node.sdo.download(0x2000, 0, b"\x01")
        check(False, "write to missing 0x2000 aborted")
    except SdoAbortedError as e:
        check(e.code == 0x06020000, "write to missing 0x2000 aborted with 0x06020000")
    node.sdo[0x1017].raw = 50
    node.nmt.wait_for_heartbeat(5)
    check(node.nmt.state == "PRE-OPERATIONAL", "heartbeat says pre-operational")

    node.rpdo.read()
    node.tpdo.read()
    node.rpdo[1].clear()
    node.rpdo[1].add_variable(0x6040)
    node.rpdo[1].add_variable(0x6071)
    node.rpdo[1].trans_type = 1
    node.rpdo[1].enabled = True
    node.tpdo[1].clear()
    node.tpdo[1].add_variable(0x6041)
    node.tpdo[1].add_variable(0x6064)
    node.tpdo[1].add_variable(0x6077)
    node.tpdo[1].trans_type = 1
    node.tpdo[1].enabled = True
    node.tpdo[2].clear()
    node.tpdo[2].add_variable(0x606C)
    node.tpdo[2].trans_type = 1
    node.tpdo[2].enabled = True
    node.rpdo.save()
    node.tpdo.save()
    check(node.sdo[0x1A00][3].raw == 0x60770010, "TPDO1 mapping written by canopen's PDO API")
    check(node.sdo[0x1600][0].raw == 2, "RPDO1 mapping count 2")

    node.nmt.state = "OPERATIONAL"
    time.sleep(0.2)
    net.sync.start(0.01)
    rpdo = node.rpdo[1]
    rpdo["Controlword"].raw = 0
    rpdo["Target torque"].raw = 0
    rpdo.start(0.01)

    def wait_state(want, secs=5.0):
        end = time.time() + secs
        while time.time() < end:
            node.tpdo[1].wait_for_reception(1.0)
            sw = node.tpdo[1]["Statusword"].raw
            if power_state(sw) == want:
                return sw
        return None

    for cw, want in [(0x06, "RTSO"), (0x07, "SO"), (0x0F, "OE")]:
        rpdo["Controlword"].raw = cw
        rpdo.update()
        check(wait_state(want) is not None, "controlword %#06x -> %s over PDOs with SYNC" % (cw, want))
    rpdo["Target torque"].raw = 100
    rpdo.update()
    ok = False
    end = time.time() + 5
    while time.time() < end and not ok:
        node.tpdo[1].wait_for_reception(1.0)
        ok = node.tpdo[1]["Torque actual value"].raw == 100
    check(ok, "target torque 100 permille echoed as torque actual")
    p0 = node.tpdo[1]["Position actual value"].raw
    time.sleep(0.5)
    node.tpdo[1].wait_for_reception(1.0)
    node.tpdo[2].wait_for_reception(1.0)
    check(node.tpdo[1]["Position actual value"].raw > p0, "position actual rises under torque")
    check(node.tpdo[2]["Velocity actual value"].raw > 0, "velocity actual from TPDO2")
    rpdo["Controlword"].raw = 0x02
    rpdo["Target torque"].raw = 0
    rpdo.update()
    check(wait_state("QSA") is not None, "quick stop -> quick stop active")
    rpdo.stop()
    net.sync.stop()
    net.disconnect()


def drive(iface, eds, seconds, ready_file):
    net = canopen.Network()
    net.connect(interface="socketcan", channel=iface)
    node = canopen.LocalNode(NODE, eds)
    net.add_node(node)
    st = {"nmt": 0x7F, "power": "SOD", "cw": 0, "rpdo": None, "theta": 0.0, "seen": set()}
    lock = threading.Lock()

    def get(index, sub):
        try:
            if isinstance(node.object_dictionary[index], canopen.objectdictionary.ODVariable):
                return node.sdo[index].raw
            return node.sdo[index][sub].raw
        except Exception:
            return 0

    def mapping(index):
        n = get(index, 0)
        return [get(index, i) for i in range(1, n + 1)]

    def on_nmt(can_id, data, ts):
        if len(data) != 2 or data[1] not in (0, NODE):
            return
        cs = data[0]
        with lock:
            if cs in (0x81, 0x82):
                st["seen"].add("reset")
                st["nmt"] = 0x7F
                net.send_message(0x700 + NODE, [0])
            elif cs == 0x80:
                st["nmt"] = 0x7F
            elif cs == 0x01:
                st["seen"].add("start")
                st["nmt"] = 0x05
            elif cs == 0x02:
                st["nmt"] = 0x04

    def on_rpdo(can_id, data, ts):
        with lock:
            st["rpdo"] = bytes(data)

    def statusword():
        return {"SOD": 0x0250, "RTSO": 0x0231, "SO": 0x0233, "OE": 0x0237, "QSA": 0x0217, "FAULT": 0x0218}[st["power"]]

    def on_sync(can_id, data, ts):
        with lock:
            if st["nmt"] != 0x05:
                return
            st["seen"].add("sync")
            raw = st["rpdo"]
            torque = 0
            if raw is not None:
                off = 0
                for e in mapping(0x1600):
                    n = (e & 0xFF) // 8
                    v = int.from_bytes(raw[off:off + n], "little", signed=True)
                    if e >> 16 == 0x6040:
                        cw = v & 0xFFFF
                        p = st["power"]
                        if cw & 0x82 == 0:
                            p = "SOD"
                        elif cw & 0x86 == 0x02:
                            p = "QSA" if p == "OE" else "SOD"
                        elif cw & 0x87 == 0x06:
                            p = "RTSO" if p in ("SOD", "SO", "OE", "RTSO") else p
                        elif cw & 0x8F == 0x07:
                            p = "SO" if p in ("RTSO", "OE", "SO") else p
                        elif cw & 0x8F == 0x0F:
                            p = "OE" if p in ("SO", "OE") else p
                        if p == "OE":
                            st["seen"].add("OE")
                        st["power"] = p
                    elif e >> 16 == 0x6071:
                        torque = v
                    off += n
            if st["power"] != "OE":
                torque = 0
            if torque != 0:
                st["seen"].add("torque")
            st["theta"] += torque
            values = {0x6041: statusword(), 0x6064: int(st["theta"]), 0x606C: torque, 0x6077: torque}
            for comm, mapi in ((0x1800, 0x1A00), (0x1801, 0x1A01)):
                cob = get(comm, 1)
                if cob & 0x80000000 or get(comm, 2) != 1:
                    continue
                out = b""
                for e in mapping(mapi):
                    n = (e & 0xFF) // 8
                    out += int(values.get(e >> 16, 0)).to_bytes(n, "little", signed=True)
                net.send_message(cob & 0x7FF, out)

    # What a drive's firmware does: rated torque (0x6076, mN·m) and the mode
    # display following the mode written.
    node.set_data(0x6076, 0, struct.pack("<I", 128))

    def on_write(index, subindex, od, data):
        if index == 0x6060:
            node.set_data(0x6061, 0, bytes(data))

    node.add_write_callback(on_write)
    net.subscribe(0x000, on_nmt)
    net.subscribe(0x200 + NODE, on_rpdo)
    net.subscribe(0x080, on_sync)
    if ready_file:
        # Python starts slowly in the guest: the master waits for this.
        with open(ready_file, "w") as f:
            f.write("ready\n")
    print("slave ready", flush=True)
    # The heartbeat producer: canopen's NmtSlave starts it on a 0x1017 write;
    # keep its state byte in step with ours.
    end = time.time() + seconds
    while time.time() < end:
        with lock:
            node.nmt._state = st["nmt"]
        node.nmt.update_heartbeat()
        time.sleep(0.02)
    print("seen:", sorted(st["seen"]), "0x6060 =", get(0x6060, 0), "0x1A00 =", [hex(x) for x in mapping(0x1A00)], flush=True)
    check({"reset", "start", "sync", "OE", "torque"} <= st["seen"], "master reset, started, synced, enabled, commanded torque")
    check(get(0x6060, 0) == 10, "master wrote 0x6060 = 10")
    check(get(0x1400, 5) > 0 or get(0x1016, 1) > 0, "master set a drive-side watchdog")
    check(get(0x6007, 0) == 2, "master set 0x6007 = 2 (disable voltage when it is lost)")
    # 0x6072 from the master's force limit (50 N, 244.14 per mille of 128 mN*m), rounded down.
    check(get(0x6072, 0) == 244, "master derived 0x6072 = 244 from its force limit and 0x6076")
    net.disconnect()


if __name__ == "__main__":
    mode, iface, eds = sys.argv[1], sys.argv[2], sys.argv[3]
    if mode == "master":
        master(iface, eds)
    else:
        drive(iface, eds, float(sys.argv[4]), sys.argv[5] if len(sys.argv) > 5 else None)
