#!/usr/bin/env python3
"""Reads a proxgripd MCAP recording with the PyPI `mcap` package (an outside
reader, not this crate's code) and checks it against the telemetry CSV of the
same run: channels, schemas, message counts against the tick count, and
values row by row. Run by tests/telemetry.rs:

    check_mcap.py RUN/grasp.mcap RUN/telemetry.csv

Exit 0 if every check passed, 1 with the failed check on stderr.
"""
import csv
import json
import math
import sys

from mcap.reader import make_reader

EXPECTED = {
    "/proxgrip/fingers": "proxgrip.Fingers",
    "/proxgrip/controller": "proxgrip.Controller",
    "/proxgrip/state": "proxgrip.State",
    "/proxgrip/log": "foxglove.Log",
    "/can/frames": "proxgrip.CanFrame",
    "/proxgrip/scene": "foxglove.SceneUpdate",
}
STATES = ["idle", "approaching", "contact", "holding", "releasing", "fault"]


def fail(msg):
    print(f"check_mcap: FAIL: {msg}", file=sys.stderr)
    sys.exit(1)


def close(a, b, abs_tol, what):
    if not math.isclose(a, b, rel_tol=1e-6, abs_tol=abs_tol):
        fail(f"{what}: MCAP {a!r} vs CSV {b!r}")


def main():
    mcap_path, csv_path = sys.argv[1], sys.argv[2]
    with open(csv_path, newline="") as f:
        rows = list(csv.DictReader(f))
    if len(rows) < 100:
        fail(f"CSV has only {len(rows)} rows")

    msgs = {t: [] for t in EXPECTED}
    with open(mcap_path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        if summary is None:
            fail("no summary section (file not finished)")
        topics = {c.topic: c for c in summary.channels.values()}
        if set(topics) != set(EXPECTED):
            fail(f"channels {sorted(topics)} != {sorted(EXPECTED)}")
        for topic, name in EXPECTED.items():
            ch = topics[topic]
            sc = summary.schemas[ch.schema_id]
            if (sc.name, sc.encoding, ch.message_encoding) != (name, "jsonschema", "json"):
                fail(f"{topic}: schema {sc.name}/{sc.encoding}, encoding {ch.message_encoding}")
            js = json.loads(sc.data)
            if js.get("title") != name or js.get("type") != "object":
                fail(f"{topic}: JSON Schema title {js.get('title')!r}")
        for _schema, channel, message in reader.iter_messages():
            msgs[channel.topic].append((message.log_time, json.loads(message.data)))
        stats = summary.statistics

    n = len(rows)
    for topic in ("/proxgrip/fingers", "/proxgrip/controller", "/proxgrip/state"):
        if len(msgs[topic]) != n:
            fail(f"{topic}: {len(msgs[topic])} messages for {n} ticks (CSV rows)")
    scene = len(msgs["/proxgrip/scene"])
    if not n // 20 <= scene <= n // 20 + 1:
        fail(f"/proxgrip/scene: {scene} messages for {n} ticks (50 Hz of 1 kHz)")
    total = sum(len(v) for v in msgs.values())
    if stats is None or stats.message_count != total:
        fail(f"statistics message_count {stats and stats.message_count} != {total} read")

    for topic, seq in msgs.items():
        times = [t for t, _ in seq]
        if times != sorted(times):
            fail(f"{topic}: log times not monotonic")

    for i, row in enumerate(rows):
        t_f, fm = msgs["/proxgrip/fingers"][i]
        _, cm = msgs["/proxgrip/controller"][i]
        _, sm = msgs["/proxgrip/state"][i]
        close(fm["t_ns"] * 1e-9, float(row["t_s"]), 1e-6, f"row {i} t")
        if not (cm["t_ns"] == sm["t_ns"] == fm["t_ns"]):
            fail(f"row {i}: channels disagree on t_ns")
        ts = fm["timestamp"]
        if ts["sec"] * 1_000_000_000 + ts["nsec"] != t_f:
            fail(f"row {i}: timestamp field != log time")
        for j in (0, 1):
            k = j + 1
            close(fm["x"][j], float(row[f"x{k}"]), 1e-7, f"row {i} x{k}")
            close(fm["v"][j], float(row[f"v{k}"]), 1e-6, f"row {i} v{k}")
            close(fm["xi"][j], float(row[f"xi{k}"]), 1e-12, f"row {i} xi{k}")
            close(fm["l"][j], float(row[f"l{k}"]), 1e-6, f"row {i} l{k}")
            close(fm["u"][j], float(row[f"u{k}"]), 1e-5, f"row {i} u{k}")
            close(cm["f_p"][j], float(row[f"f_p{k}"]), 1e-5, f"row {i} f_p{k}")
        for key, col, tol in (("k_i", "k_i", 1e-4), ("d_i", "d_i", 1e-4),
                              ("f_s", "f_s", 1e-5), ("f_pd", "f_pd", 1e-4)):
            close(cm[key], float(row[col]), tol, f"row {i} {key}")
        if int(cm["gate"]) != int(row["gate"]):
            fail(f"row {i}: gate")
        if sm["state_code"] != int(row["state"]) or sm["fault_code"] != int(row["fault"]):
            fail(f"row {i}: state/fault {sm} vs CSV {row['state']}/{row['fault']}")
        if sm["state"] != STATES[sm["state_code"]]:
            fail(f"row {i}: state name {sm['state']!r}")

    # The grasp is in the recording: approach, contact, adaptation of K_i.
    seen = [sm["state"] for _, sm in msgs["/proxgrip/state"]]
    for s in ("idle", "approaching", "contact"):
        if s not in seen:
            fail(f"state {s} never recorded")
    logs = [m["message"] for _, m in msgs["/proxgrip/log"]]
    if not any("approaching" in m for m in logs) or not any("contact" in m for m in logs):
        fail(f"log lacks the state changes: {logs}")

    can = [m for _, m in msgs["/can/frames"]]
    rx = [m for m in can if m["dir"] == "rx"]
    tx = [m for m in can if m["dir"] == "tx"]
    # 2 sensor samples + 2 drive feedbacks in, 2 commands out per tick (+ status at 100 Hz).
    if not (3 * n <= len(rx) <= 5 * n and 1.5 * n <= len(tx) <= 4 * n):
        fail(f"/can/frames: {len(rx)} rx, {len(tx)} tx for {n} ticks")
    for m in can[:100]:
        if len(m["data"]) != m["dlc"] or not 0 <= m["id"] <= 0x7FF:
            fail(f"bad CAN frame {m}")

    t_last, last = msgs["/proxgrip/scene"][-1]
    cubes = {e["id"]: e["cubes"] for e in last["entities"]}
    if len(cubes.get("fingers", [])) != 2 or len(cubes.get("object", [])) != 1:
        fail(f"scene: {cubes}")
    fm = dict(msgs["/proxgrip/fingers"])[t_last]
    right_finger = cubes["fingers"][0]["pose"]["position"]["x"] - cubes["fingers"][0]["size"]["x"] / 2
    close(right_finger, fm["x"][0], 1e-9, "scene: finger 1 inner face at x1")

    print(f"check_mcap: OK: {n} ticks, {total} messages "
          f"({len(rx)} CAN rx, {len(tx)} tx, {scene} scenes, {len(logs)} log lines)")


if __name__ == "__main__":
    main()
