"""An independent publisher of a live rig: the documented wire format (README, "Live wire
format"; docs/live.md), written against zenoh and the standard library alone, no kinfuse
import, so that the fuser is tested against what the docs promise rather than against its own
publisher. On 127.0.0.1 with explicit endpoints (scouting off), bounded in time.

A hardware-synchronised rig: every sensor's frames go out at start + (device time - t0), as
body tracking hands a sensor PC its frames (sample streams with subordinate delays of 160 us
go out 160 us apart); `late` hands one sensor's frames over that much later (a PC whose tracker
lags), `silent` drops a sensor's frames for a while (its publisher stays, token and all: a
tracker that stalled). Optional parts of the wire (attachment, liveliness token, header fields
beyond the body-stream header) can each be left out.

Run as `python -m tests.indie_rig --connect tcp/127.0.0.1:PORT --rig R --stream s0=a.jsonl ...`;
it prints one JSON line when done: {"handed": {sensor: [[device usec, wall ns], ...]}}.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import sys
import time


def read_stream(path: str) -> tuple[dict, list[tuple[int, bytes]]]:
    """(header record, [(device timestamp_usec, frame line without newline)])."""
    with open(path, "rb") as f:
        header = json.loads(f.readline())
        frames = [(json.loads(line)["timestamp_usec"], line.rstrip(b"\n")) for line in f
                  if line.strip()]
    return header, frames


def zenoh_config(connect: str):
    import zenoh

    config = zenoh.Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    config.insert_json5("listen/endpoints", "[]")
    config.insert_json5("connect/endpoints", json.dumps([connect]))
    return config


def publish(connect: str, rig: str, streams: dict[str, str], start_in_s: float = 1.0,
            late_usec: dict[str, int] | None = None,
            silent: dict[str, tuple[float, float]] | None = None, attachment: bool = True,
            token: bool = True, header_extras: bool = True, seconds: float | None = None,
            wait_matching_s: float = 20.0) -> dict[str, list[tuple[int, int]]]:
    """Publish the streams (sensor -> body-stream JSONL path) as rig `rig`; returns per sensor
    the (device usec, wall ns) of each frame handed over. silent: sensor -> (from s, for s)
    after the first frame; seconds: stop after this much device time."""
    import zenoh

    late_usec = late_usec or {}
    silent = silent or {}
    data = {s: read_stream(p) for s, p in streams.items()}
    t0 = min(frames[0][0] for _, frames in data.values())
    session = zenoh.open(zenoh_config(connect))
    entities = []
    try:
        zid = str(session.zid())
        pubs, headers = {}, {}
        for sensor, (header, _) in data.items():
            hkey = f"kinfuse/{rig}/{sensor}/header"
            head = dict(header, sensor=sensor)
            if header_extras:
                head.update(host=socket.gethostname(), publisher=zid,
                            publisher_start_utc=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
            payload = headers[sensor] = json.dumps(head).encode()
            entities.append(session.declare_queryable(
                hkey, lambda q, k=hkey, p=payload: q.reply(k, p)))
            if token:
                entities.append(session.liveliness().declare_token(
                    f"kinfuse/{rig}/{sensor}/publisher/{zid}"))
            pubs[sensor] = session.declare_publisher(
                f"kinfuse/{rig}/{sensor}/bodies", express=True,
                congestion_control=zenoh.CongestionControl.BLOCK)
            entities.append(pubs[sensor])
            session.put(hkey, payload)
        end = time.monotonic() + wait_matching_s  # frames put before a subscriber go nowhere
        while not all(p.matching_status.matching for p in pubs.values()):
            if time.monotonic() > end:
                raise RuntimeError("indie_rig: no subscriber of every sensor")
            time.sleep(0.01)
        for sensor, payload in headers.items():  # again, now that a subscriber is there
            session.put(f"kinfuse/{rig}/{sensor}/header", payload)
        start_ns = time.time_ns() + int(start_in_s * 1e9)
        plan = sorted(
            (start_ns + (d - t0) * 1000 + late_usec.get(s, 0) * 1000, d, s, line)
            for s, (_, frames) in data.items() for d, line in frames
            if not (s in silent and silent[s][0] <= (d - t0) / 1e6 < sum(silent[s]))
            and (seconds is None or (d - t0) / 1e6 <= seconds))
        handed: dict[str, list[tuple[int, int]]] = {s: [] for s in data}
        for due_ns, d, s, line in plan:
            while True:
                wait = (due_ns - time.time_ns()) / 1e9
                if wait <= 0:
                    break
                time.sleep(min(wait, 0.05) if wait > 0.002 else 0)  # the last ms spun: exact
            now = time.time_ns()
            if attachment:
                att = json.dumps({"publisher": zid, "sent_usec": now // 1000}).encode()
                pubs[s].put(line, attachment=att)
            else:
                pubs[s].put(line)
            handed[s].append((d, now))
        time.sleep(0.5)  # the last frames leave before the token goes
        return handed
    finally:
        for e in reversed(entities):
            try:
                e.undeclare()
            except Exception:  # noqa: BLE001 - the session may be closing
                pass
        session.close()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--connect", required=True)
    ap.add_argument("--rig", required=True)
    ap.add_argument("--stream", action="append", required=True, metavar="SENSOR=PATH")
    ap.add_argument("--late", action="append", default=[], metavar="SENSOR=USEC")
    ap.add_argument("--silent", action="append", default=[], metavar="SENSOR=FROM_S:FOR_S")
    ap.add_argument("--start-in", type=float, default=1.0)
    ap.add_argument("--seconds", type=float)
    ap.add_argument("--no-attachment", action="store_true")
    ap.add_argument("--no-token", action="store_true")
    ap.add_argument("--bare-header", action="store_true",
                    help="the body-stream header only (no host, publisher, start)")
    a = ap.parse_args(argv)
    streams = dict(x.split("=", 1) for x in a.stream)
    late = {k: int(v) for k, v in (x.split("=", 1) for x in a.late)}
    silent = {}
    for x in a.silent:
        k, v = x.split("=", 1)
        f, n = v.split(":")
        silent[k] = (float(f), float(n))
    try:
        handed = publish(a.connect, a.rig, streams, a.start_in, late, silent,
                         attachment=not a.no_attachment, token=not a.no_token,
                         header_extras=not a.bare_header, seconds=a.seconds)
    except KeyboardInterrupt:
        return 130
    sys.stdout.write(json.dumps({"handed": handed, "pid": os.getpid()}) + "\n")
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())


# --- comparing a live output with the file fuse of the same streams -------------------------


def published_streams(streams: dict[str, str], handed: dict, out_dir) -> list:
    """The streams as they went out (a silent stretch left out): body-stream files in out_dir."""
    from pathlib import Path

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for sensor, path in streams.items():
        header, frames = read_stream(path)
        sent = {d for d, _ in handed[sensor]}
        p = out_dir / f"{sensor}.bodies.jsonl"
        p.write_bytes(b"\n".join([json.dumps(header).encode()]
                                 + [line for d, line in frames if d in sent]) + b"\n")
        paths.append(p)
    return paths


def compare_live_with_files(live_lines: list[bytes], file_lines: list[bytes], reference: str,
                            from_s: float = 10.0, end_margin_s: float = 0.5) -> dict:
    """Frame by frame, from `from_s` after the file fuse's first frame to `end_margin_s` before
    the live output's last: each file instant found in the live output by the reference
    sensor's device timestamp (device_usec), the same person ids in the same order, and the
    largest joint difference per instant (mm)."""
    file = [json.loads(x) for x in file_lines[1:] if x.strip()]
    live = [json.loads(x) for x in live_lines[1:] if x.strip()]
    by_device = {f["device_usec"][reference]: f for f in live
                 if reference in f.get("device_usec", {})}
    t0 = file[0]["timestamp_usec"]
    last = max(by_device) - int(end_margin_s * 1e6)
    missing, ids_differ, diffs = [], [], []
    for f in file:
        t = f["timestamp_usec"]
        if t < t0 + from_s * 1e6 or t > last:
            continue
        g = by_device.get(t)
        if g is None:
            missing.append(t)
            continue
        if [b["id"] for b in f["bodies"]] != [b["id"] for b in g["bodies"]]:
            ids_differ.append(t)
            continue
        d = 0.0
        for p, q in zip(f["bodies"], g["bodies"], strict=True):
            a = [x for row in p["joint_positions"] for x in row]
            b = [x for row in q["joint_positions"] for x in row]
            d = max([d] + [abs(u - v) for u, v in zip(a, b, strict=True)])
        diffs.append(d)
    n = len(missing) + len(ids_differ) + len(diffs)
    within = sum(1 for d in diffs if d <= 2.0)
    return {"instants": n, "missing": missing, "ids_differ": ids_differ,
            "within_2mm": within / n if n else 0.0, "max_mm": max(diffs, default=0.0)}
