#!/usr/bin/env python3
"""Connects to proxgripd's live view with the PyPI `websockets` client (an
outside client, not the Foxglove SDK) while a grasp runs, and checks the
Foxglove WebSocket protocol: subprotocol negotiation, serverInfo, advertise,
subscribe, binary Message Data decoded as the advertised JSON. Run by
tests/telemetry.rs:

    check_live.py PROXGRIPD OUTDIR [SUBPROTOCOL]

Starts `PROXGRIPD --sim --grasp --hold 10 --live 127.0.0.1:0 --out OUTDIR`,
reads the bound address from its log, connects, subscribes to the fingers,
controller, state and scene channels, and checks what arrives. Exit 0 if
every check passed, 1 with the failed check on stderr.
"""
import asyncio
import json
import os
import re
import struct
import subprocess
import sys
import threading
import time

import websockets

WANT = ["/proxgrip/fingers", "/proxgrip/controller", "/proxgrip/state", "/proxgrip/scene"]


PROC = None
LOG = []


def fail(msg):
    print(f"check_live: FAIL: {msg}", file=sys.stderr)
    if PROC is not None:
        if PROC.poll() is None:
            PROC.kill()
        PROC.wait()
        time.sleep(0.2)
        print("proxgripd stderr (tail):\n" + "".join(LOG[-30:]), file=sys.stderr)
    sys.exit(1)


def start(exe, out):
    env = dict(os.environ, NO_COLOR="1")
    p = subprocess.Popen(
        [exe, "--sim", "--grasp", "--hold", "10", "--live", "127.0.0.1:0", "--out", out],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
    log = []
    found = threading.Event()

    # Keep draining stderr: a full pipe would block the daemon's logging threads.
    def drain():
        for line in p.stderr:
            log.append(line)
            if re.search(r"url=ws://([0-9.]+:[0-9]+)", line):
                found.set()

    threading.Thread(target=drain, daemon=True).start()
    if found.wait(20):
        addr = next(re.search(r"url=ws://([0-9.]+:[0-9]+)", ln).group(1)
                    for ln in log if "url=ws://" in ln)
        return p, addr, log
    p.kill()
    fail("no 'live view ... listening' line from proxgripd:\n" + "".join(log))


async def session(addr, proto):
    async with websockets.connect(f"ws://{addr}/", subprotocols=[proto],
                                  max_size=1 << 22, open_timeout=10) as ws:
        if ws.subprotocol != proto:
            fail(f"server chose subprotocol {ws.subprotocol!r}, offered {proto!r}")
        info = json.loads(await asyncio.wait_for(ws.recv(), 10))
        if info.get("op") != "serverInfo" or info.get("name") != "proxgripd":
            fail(f"first message not serverInfo: {info}")
        adv = json.loads(await asyncio.wait_for(ws.recv(), 10))
        if adv.get("op") != "advertise":
            fail(f"second message not advertise: {adv}")
        chans = {c["topic"]: c for c in adv["channels"]}
        for t in WANT + ["/proxgrip/log", "/can/frames"]:
            if t not in chans:
                fail(f"channel {t} not advertised: {sorted(chans)}")
            c = chans[t]
            if c["encoding"] != "json" or c["schemaEncoding"] != "jsonschema":
                fail(f"{t}: encoding {c['encoding']}/{c['schemaEncoding']}")
            if json.loads(c["schema"]).get("title") != c["schemaName"]:
                fail(f"{t}: schema title != schemaName {c['schemaName']}")
        subs = {i + 1: chans[t] for i, t in enumerate(WANT)}
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": sid, "channelId": c["id"]} for sid, c in subs.items()]}))
        got = {t: [] for t in WANT}
        # Collect for 4 s from the first message. The bounds are loose: the
        # machine may be loaded (the daemon's loop is SCHED_FIFO, this client not).
        t_end = None
        while t_end is None or time.monotonic() < t_end:
            try:
                m = await asyncio.wait_for(ws.recv(), 10)
            except asyncio.TimeoutError:
                fail("no message for 10 s while subscribed")
            if isinstance(m, str):
                continue
            if t_end is None:
                t_end = time.monotonic() + 4.0
            if m[0] != 1:
                fail(f"binary opcode {m[0]} (want 1, Message Data)")
            sid, log_time = struct.unpack_from("<IQ", m, 1)
            if sid not in subs:
                fail(f"message for unknown subscription {sid}")
            got[subs[sid]["topic"]].append((log_time, json.loads(m[13:])))
        # Unsubscribe from everything: the stream stops.
        await ws.send(json.dumps({"op": "unsubscribe", "subscriptionIds": list(subs)}))
        return got


def main():
    exe, out = sys.argv[1], sys.argv[2]
    proto = sys.argv[3] if len(sys.argv) > 3 else "foxglove.websocket.v1"
    global PROC, LOG
    p, addr, LOG = start(exe, out)
    PROC = p
    try:
        got = asyncio.run(session(addr, proto))
    except Exception as e:  # noqa: BLE001 - report with the daemon's log
        fail(f"client error: {e!r}")
    finally:
        try:
            p.wait(timeout=30)
        except subprocess.TimeoutExpired:
            fail("proxgripd did not exit")
    for t in WANT:
        if len(got[t]) < 20:
            fail(f"{t}: only {len(got[t])} messages in 4 s")
    fingers = [m for _, m in got["/proxgrip/fingers"]]
    # 4 s at the default 50 Hz: about 200 per channel, never the full 1 kHz.
    if len(fingers) > 600:
        fail(f"{len(fingers)} fingers messages in 4 s: the live rate is not applied")
    x1 = [m["x"][0] for m in fingers]
    if max(x1) - min(x1) < 1e-3:
        fail(f"finger 1 did not move while the grasp ran: {min(x1)}..{max(x1)}")
    times = [t for t, _ in got["/proxgrip/fingers"]]
    if times != sorted(times):
        fail("log times not monotonic")
    states = {m["state"] for _, m in got["/proxgrip/state"]}
    if not states & {"approaching", "contact", "holding"}:
        fail(f"no grasp state seen: {states}")
    k_i = [m["k_i"] for _, m in got["/proxgrip/controller"]]
    if not any(k > 0 for k in k_i):
        fail("K_i never positive")
    scene = got["/proxgrip/scene"][-1][1]
    ids = sorted(e["id"] for e in scene["entities"])
    if ids != ["fingers", "object"] or len(scene["entities"][0]["cubes"]) != 2:
        fail(f"scene entities {ids}")
    if p.returncode not in (0, 1):
        fail(f"proxgripd exit {p.returncode}")
    print(f"check_live: OK ({proto}): " + ", ".join(f"{t} {len(v)}" for t, v in got.items())
          + f"; states {sorted(states)}")


if __name__ == "__main__":
    main()
