"""Live fusion (issue 14): 4 `kinfuse publish` processes (one sensor each, 6 people, 30 Hz) and
`kinfuse fuse --subscribe`, on 127.0.0.1 only: the fuser listens on an explicit endpoint, the
publishers connect to it (explicit endpoints: multicast scouting and gossip off).

The session is `kinfuse record --device sim --scene room4 --sensors 4 --people 6 --no-depth`
(quick: 12 s; full: 60 s, the issue's figure). Each publisher reads its body stream from stdin
(`kinfuse publish -`), which the benchmark writes frame by frame at the frames' device times
from one common start, as body tracking hands a sensor PC its frames: the four sensors run in
step like a hardware-synchronised rig whatever their processes' start-up took (seconds, on a
loaded machine), and each publisher publishes a frame as it gets it.

Figures:
- latency, the fuser's own (`--stats`): from the last input of an instant being published (the
  publisher's send time, carried with each frame) to its fused line being written; and from
  outside: from the benchmark handing a publisher the instant's last frame to the fused line
  coming out of the fuser's stdout (`-o -`, flushed per frame), i.e. the publisher's read and
  the pipe included. The instant of a fused line is found by aligning the live output with a
  file fuse of the same streams (the live clock is the fuser's own): the time shift whose people
  agree best.
- instants lost: instants of the file fuse within the live output's span with no live line;
  sensor frames not fused (late or missed, per the fuser's counts).
- CPU per process: user + system seconds (os.wait4's rusage) over its wall time.
- agreement with `kinfuse fuse` of the same files: of exactly the frames the live fuser fused
  (its --stats list them as runs of device times), person-frames with the same id and the
  largest joint position difference; the frames it did not fuse (late after --max-wait-ms,
  missed, a restarted sensor's warm-up) counted apart, with the agreement against a file fuse
  of the complete streams.
- the same with one publisher killed (SIGKILL) a third in and restarted half-way, fed from the
  instant the rig is at then (its device clock runs on): instants lost (0: fusion goes on with
  the others) and the time from its first frame back to the first fused person it is a source
  of (<= 1 s).
- the full run adds issue 20's independent rigs (rig_rows; `python -m benchmarks.bench_live
  --rigs` runs them alone): a publisher the project did not write (tests/indie_rig.py), 2
  sensors x 6 people walking, hardware-synchronised, sensor1 silent 10-13 s; and the same with
  sensor1 handed over 200 ms late (--max-wait-ms 300). Per rig, 3 seeds: instants from 10 s
  missing or with other ids than the file fuse of the streams as published, instants within
  2 mm on every joint, and latency p99 from 10 s (frame handed over -> fused line on stdout),
  with the whole run's beside it.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import orjson

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # tests.indie_rig: the independent publisher the rigs use
    sys.path.insert(0, str(ROOT))
RIG = "bench"
FRAME_USEC = 33_333
RATE_HZ = 30  # the simulated sensors' exact rate: frames at round(k * 1e6 / 30) us (a rate of
# 1e6 / FRAME_USEC drifts 0.33 us a frame from them and, after 50 s, past the 1 ms within which a
# file fuse takes a frame as it is: it interpolated there, 11 mm off the live output)
MAX_WAIT_MS = 50.0  # the fuser's default --max-wait-ms
SENSORS = 4
PEOPLE = 6
START_TIMEOUT_S = 60.0  # processes importing on a loaded 2-core machine


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _kinfuse(*args) -> list[str]:
    return [sys.executable, "-m", "kinfuse", *map(str, args)]


def _env() -> dict:
    return dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")


# --- the session -----------------------------------------------------------------------------


def make_session(d: Path, seconds: float) -> tuple[list[Path], Path]:
    """A simulated 4-sensor, 6-person session (body streams only) via the real record command."""
    subprocess.run(_kinfuse("record", "--device", "sim", "--scene", "room4", "--sensors", SENSORS,
                            "--people", PEOPLE, "--seconds", seconds, "--no-depth", "-q",
                            "-o", d, "--force"), check=True, env=_env(), timeout=1800)
    streams = sorted(d.glob("*.bodies.jsonl"))
    assert len(streams) == SENSORS, streams
    return streams, d / "truth" / "extrinsics.json"


def file_fuse(streams, extrinsics, out: Path) -> Path:
    # --lookahead 0: live fusion writes each instant at once, so the file fuse compared must too
    subprocess.run(_kinfuse("fuse", *streams, "-e", extrinsics, "-o", out, "-q", "--lookahead",
                            "0"), check=True,
                   env=_env(), timeout=1800)
    return out


def read_stream(path: Path) -> tuple[bytes, list[tuple[int, bytes]]]:
    """(header line, [(device timestamp_usec, frame line)])."""
    with open(path, "rb") as f:
        header = f.readline()
        lines = [line for line in f if line.strip()]
    return header, [(orjson.loads(line)["timestamp_usec"], line) for line in lines]


def read_fused(lines) -> list[dict]:
    """Fused frame records (the header skipped) as {t, ids, pos (P,J,3), sources}."""
    out = []
    for line in lines:
        if not line.strip():
            continue
        rec = orjson.loads(line)
        if "timestamp_usec" not in rec:
            continue  # the header
        bodies = rec["bodies"]
        out.append({"t": int(rec["timestamp_usec"]), "ids": [int(b["id"]) for b in bodies],
                    "pos": np.array([b["joint_positions"] for b in bodies], float),
                    "sources": [{s["sensor"] for s in b["sources"]} for b in bodies]})
    return out


# --- processes -------------------------------------------------------------------------------


class Proc:
    """A subprocess (its own process group) whose CPU time comes from its rusage when reaped."""

    def __init__(self, name: str, args: list[str], stdin=None, stdout=None):
        self.name = name
        self.started = time.perf_counter()
        self.p = subprocess.Popen(args, stdin=stdin, stdout=stdout, stderr=subprocess.PIPE,
                                  env=_env(), cwd=ROOT, start_new_session=True)
        self.cpu_s = self.wall_s = None
        self.hung = False  # did not end within stop()'s timeout: killed
        self.stderr = b""
        self._err = threading.Thread(target=self._drain, daemon=True)
        self._err.start()

    def _drain(self):
        self.stderr = self.p.stderr.read()

    def stop(self, sig=signal.SIGINT, timeout: float = 20.0) -> None:
        """Send sig (Ctrl-C by default), wait (kill if it hangs) and take its CPU time."""
        if self.cpu_s is not None:
            return
        if self.alive():
            try:
                self.p.send_signal(sig)
            except ProcessLookupError:
                pass
        deadline = time.perf_counter() + timeout
        while True:
            try:
                pid, status, usage = os.wait4(self.p.pid, os.WNOHANG)
            except ChildProcessError:  # reaped by Popen.poll already: no rusage
                pid, status, usage = self.p.pid, 0, None
            if pid:
                break
            if time.perf_counter() > deadline:
                self.hung = True
                self.p.kill()
                pid, status, usage = os.wait4(self.p.pid, 0)
                break
            time.sleep(0.02)
        if usage is not None:
            self.p.returncode = os.waitstatus_to_exitcode(status)
        self.wall_s = time.perf_counter() - self.started
        self.cpu_s = (usage.ru_utime + usage.ru_stime) if usage is not None else float("nan")
        self._err.join(5)

    def alive(self) -> bool:
        try:
            return os.waitid(os.P_PID, self.p.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT) is None
        except ChildProcessError:
            return False


def _connections_to(port: int) -> int:
    """Established TCP connections from 127.0.0.1 to 127.0.0.1:port (the publishers' links to
    the fuser), from /proc/net/tcp."""
    target = f"0100007F:{port:04X}"
    n = 0
    with open("/proc/net/tcp") as f:
        next(f)
        for line in f:
            parts = line.split()
            if parts[2] == target and parts[3] == "01":  # rem_address, ESTABLISHED
                n += 1
    return n


def _wait_until(cond, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            raise RuntimeError(f"bench_live: timed out waiting for {what}")
        time.sleep(0.05)


class LineReader:
    """The fuser's stdout: each line with the time it came out (ns, wall clock)."""

    def __init__(self, pipe):
        self.lines: list[tuple[int, bytes]] = []
        self.thread = threading.Thread(target=self._read, args=(pipe,), daemon=True)
        self.thread.start()

    def _read(self, pipe):
        for line in iter(pipe.readline, b""):
            self.lines.append((time.time_ns(), line))


class Feeder:
    """Writes one sensor's frames into its publisher's stdin at start_ns + (device time - t0):
    body tracking handing the sensor PC its frames in real time. `fed` keeps when each frame
    was handed over (device usec -> wall ns)."""

    def __init__(self, proc: Proc, frames: list[tuple[int, bytes]], start_ns: int, t0: int):
        self.proc, self.frames, self.start_ns, self.t0 = proc, frames, start_ns, t0
        self.fed: dict[int, int] = {}
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        out = self.proc.p.stdin
        try:
            for t, line in self.frames:
                wait = (self.start_ns + (t - self.t0) * 1000 - time.time_ns()) / 1e9
                if wait > 0:
                    time.sleep(wait)
                out.write(line)
                out.flush()
                self.fed[t] = time.time_ns()
            out.close()
        except (BrokenPipeError, ValueError, OSError):
            pass  # the publisher was killed


def _publisher(sensor: str, endpoint: str, header: bytes) -> Proc:
    p = Proc(f"publish {sensor}", _kinfuse("publish", "-", "--rig", RIG, "--connect", endpoint,
                                           "-q"), stdin=subprocess.PIPE)
    p.p.stdin.write(header)  # it reads the header, then connects and announces the sensor
    p.p.stdin.flush()
    return p


def live_run(streams, extrinsics, seconds: float, kill: bool, tmp: Path) -> dict:
    """One live run: the fused lines with the times they came out, when each input frame was
    handed over, the processes (CPU), the fuser's --stats and, with kill, the restart."""
    port = _free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    data = {s.name.split(".")[0]: read_stream(s) for s in streams}
    sensors = sorted(data)
    t0 = min(frames[0][0] for _, frames in data.values())
    stats_path = tmp / f"stats_{'kill' if kill else 'steady'}.json"
    procs: list[Proc] = []
    events: dict = {}
    feeders: dict[str, list[Feeder]] = {s: [] for s in sensors}
    try:
        fuser = Proc("fuse --subscribe", _kinfuse(
            "fuse", "--subscribe", RIG, "-e", extrinsics, "-o", "-", "--listen", endpoint,
            "--max-wait-ms", MAX_WAIT_MS, "--seconds", seconds + 120, "--stats", stats_path,
            "-q"), stdout=subprocess.PIPE)
        procs.append(fuser)
        reader = LineReader(fuser.p.stdout)
        _wait_until(lambda: _listening(port), START_TIMEOUT_S, "the fuser to listen")
        pubs = {s: _publisher(s, endpoint, data[s][0]) for s in sensors}
        procs += list(pubs.values())
        _wait_until(lambda: _connections_to(port) >= len(sensors), START_TIMEOUT_S,
                    "every publisher to connect")
        time.sleep(1.0)  # their headers and tokens reach the fuser
        start = time.time_ns() + 200_000_000
        for s in sensors:
            feeders[s].append(Feeder(pubs[s], data[s][1], start, t0))
        victim = sensors[-1]
        if kill:
            time.sleep(max(0.0, (start - time.time_ns()) / 1e9) + seconds / 3)
            pubs[victim].stop(signal.SIGKILL)
            events["killed_ns"] = time.time_ns()
            restart_at = start + int(seconds / 2 * 1e9)
            time.sleep(max(0.0, (restart_at - time.time_ns()) / 1e9 - 1.0))
            again = _publisher(victim, endpoint, data[victim][0])
            procs.append(again)
            _wait_until(lambda: _connections_to(port) >= len(sensors), START_TIMEOUT_S,
                        "the restarted publisher to connect")
            time.sleep(0.5)
            now_usec = t0 + (time.time_ns() - start) // 1000 + 100_000
            rest = [(t, line) for t, line in data[victim][1] if t >= now_usec]
            events["restarted_from_usec"] = rest[0][0] if rest else None
            feeders[victim].append(Feeder(again, rest, start, t0))
        for fs in feeders.values():
            for f in fs:
                f.thread.join(seconds + 120)
        for p in procs[1:]:
            if p.alive():
                _wait_until(lambda p=p: not p.alive(), 30, f"{p.name} to end")
            p.stop()
        time.sleep(1.0)  # the last instants (max-wait) reach the output
        fuser.stop(timeout=40.0)
        reader.thread.join(10)
        fed = {s: {t: ns for f in fs for t, ns in f.fed.items()} for s, fs in feeders.items()}
        stats = json.loads(stats_path.read_text()) if stats_path.exists() else None
        return {"lines": reader.lines, "fed": fed, "procs": procs, "events": events,
                "victim": victim, "sensors": sensors, "stats": stats,
                "fuser_stderr": fuser.stderr.decode(errors="replace")}
    finally:
        for p in reversed(procs):
            p.stop(signal.SIGKILL, timeout=5)


def _listening(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


# --- analysis --------------------------------------------------------------------------------


def _pelvis_cost(a: dict, b: dict) -> float:
    """How unlike two fused frames' people are: mean nearest-pelvis distance (mm), both ways."""
    if not a["ids"] or not b["ids"]:
        return 0.0 if not a["ids"] and not b["ids"] else 1e4
    pa, pb = a["pos"][:, 0], b["pos"][:, 0]
    d = np.linalg.norm(pa[:, None] - pb[None], axis=-1)
    return float((d.min(1).mean() + d.min(0).mean()) / 2)


class Frames:
    """Fused frames by time, for nearest-instant lookups."""

    def __init__(self, frames: list[dict]):
        self.frames = sorted(frames, key=lambda f: f["t"])
        self.t = np.array([f["t"] for f in self.frames], np.int64)

    def near(self, t: int, tol: int = 2_000):
        i = int(np.searchsorted(self.t, t))
        for j in (i, i - 1):
            if 0 <= j < len(self.t) and abs(int(self.t[j]) - t) <= tol:
                return self.frames[j]
        return None


def align(live: list[dict], ref: Frames) -> int:
    """The shift (usec) with live t = file t + shift whose people agree best."""
    probe = [f for f in live if f["ids"]][:40]
    best, best_cost = None, None
    for cand in ref.frames:
        shift = probe[0]["t"] - cand["t"]
        costs = []
        for f in probe:
            g = ref.near(f["t"] - shift, tol=FRAME_USEC // 2)
            costs.append(_pelvis_cost(f, g) if g else 1e4)
        cost = float(np.median(costs))
        if best_cost is None or cost < best_cost:
            best, best_cost = shift, cost
    # the live instants sit on the fuser's grid: the shift to within a frame, then exactly
    base = [f["t"] - (ref.near(f["t"] - best, tol=FRAME_USEC // 2) or {"t": f["t"] - best})["t"]
            for f in live]
    return int(np.median(base))


def _live_frames(run: dict) -> tuple[list[dict], list[int]]:
    recs, times = [], []
    for t_ns, line in run["lines"]:
        rec = read_fused([line])
        if rec:
            recs.append(rec[0])
            times.append(t_ns)
    if not recs:
        raise RuntimeError("bench_live: the live fuser wrote no frames: "
                           + run["fuser_stderr"][-2000:])
    return recs, times


def _in_spans(t: int, spans) -> bool:
    return any(a <= t <= b for a, b, _ in spans)


def fused_streams(run: dict, streams, extrinsics, tmp: Path, name: str, exact: bool):
    """A file fuse (`--rate` the rig's frame rate, so that an instant is there whatever sensor
    misses it) of the streams as the live fuser fused them. exact: only the frames it fused
    (its --stats' fused_spans_device_usec); else every frame handed to its publisher from the
    sensor's first fused frame to its last (what late, missed and warm-up frames in between
    would have given).
    Returns (the fused frames, per sensor the device times of frames left out in exact's
    sense within that span)."""
    sensors = (run["stats"] or {}).get("sensors", {})
    out = tmp / name
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir()
    paths, left_out = [], {}
    for path in streams:
        sensor = path.name.split(".")[0]
        header, frames = read_stream(path)
        spans = sensors.get(sensor, {}).get("fused_spans_device_usec") or []
        lo = min((a for a, _, _ in spans), default=None)
        hi = max((b for _, b, _ in spans), default=None)
        inside = [(t, line) for t, line in frames if lo is not None and lo <= t <= hi]
        fed = run["fed"].get(sensor, {})  # a killed publisher's gap was never handed over
        left_out[sensor] = [t for t, _ in inside if t in fed and not _in_spans(t, spans)]
        keep = [line for t, line in inside if (_in_spans(t, spans) if exact else t in fed)]
        paths.append(out / path.name)
        paths[-1].write_bytes(header + b"".join(keep))
    fused = out / "fused.jsonl"
    subprocess.run(_kinfuse("fuse", *paths, "-e", extrinsics, "-o", fused, "-q", "--rate",
                            RATE_HZ, "--lookahead", "0"),  # as file_fuse
                   check=True, env=_env(), timeout=1800)
    return read_fused(fused.read_bytes().splitlines()), left_out


def compare(recs, ref: Frames, shift: int) -> dict:
    """Live frames against a file fuse: the same person by nearest pelvis whatever the ids."""
    id_same, compared, diffs, other_sources, unmatched, people_differ = 0, 0, [], 0, 0, 0
    pairs: dict[tuple[int, int], int] = {}  # (live id, file id) -> person-frames
    for rec in recs:
        g = ref.near(rec["t"] - shift, tol=FRAME_USEC // 3)
        if g is None:
            unmatched += 1
            continue
        people_differ += len(rec["ids"]) != len(g["ids"])
        if rec["ids"] and g["ids"]:
            d = np.linalg.norm(rec["pos"][:, None, 0] - g["pos"][None, :, 0], axis=-1)
            for i, j in enumerate(d.argmin(1)):
                if rec["sources"][i] != g["sources"][j]:
                    other_sources += 1
                    continue
                compared += 1
                pair = (rec["ids"][i], g["ids"][j])
                pairs[pair] = pairs.get(pair, 0) + 1
                id_same += rec["ids"][i] == g["ids"][j]
                diffs.append(float(np.nanmax(np.abs(rec["pos"][i] - g["pos"][j]))))
    return {"ids_same": id_same, "compared": compared, "other_sources": other_sources,
            "pairs": pairs, "unmatched": unmatched, "people_differ": people_differ,
            "max_diff_mm": max(diffs, default=0.0),
            "within_2mm": float(np.mean(np.array(diffs) <= 2.0)) if diffs else 0.0,
            "p99_diff_mm": float(np.percentile(diffs, 99)) if diffs else 0.0}


def analyse(run: dict, ref_frames: list[dict], streams, extrinsics, tmp: Path) -> dict:
    recs, times = _live_frames(run)
    full = Frames(ref_frames)
    shift = align(recs, full)
    exact_frames, left_out = fused_streams(run, streams, extrinsics, tmp, "exact", exact=True)
    ref = Frames(exact_frames)
    whole = Frames(fused_streams(run, streams, extrinsics, tmp, "whole", exact=False)[0])
    latencies, fused_dev = [], []
    for rec, t_ns in zip(recs, times, strict=True):
        g = ref.near(rec["t"] - shift, tol=FRAME_USEC // 3)
        if g is None:
            continue
        fused_dev.append(g["t"])
        handed = [fed[t] for fed in run["fed"].values() for t in _near_keys(fed, g["t"])]
        if handed:
            latencies.append((t_ns - max(handed)) / 1e6)
    first, last = min(fused_dev), max(fused_dev)
    span = [f["t"] for f in full.frames if first - FRAME_USEC // 3 <= f["t"] <= last + FRAME_USEC // 3]
    got = Frames([{"t": t} for t in fused_dev])
    lost = [t for t in span if got.near(t, FRAME_USEC // 3) is None]
    before = sum(1 for f in full.frames if f["t"] < first - FRAME_USEC // 3)
    # the frames a file fuse of the complete streams has and the live output does not: late
    # (after --max-wait-ms), missed, or a restarted sensor's warm-up; per instant of the grid
    gaps = sorted({int(round(t / FRAME_USEC)) for ts in left_out.values() for t in ts})
    out = {"frames": len(recs), "lost": lost, "before_first": before, "span": len(span),
           "latency_ms": np.array(latencies), "shift_usec": shift,
           "exact": compare(recs, ref, shift), "whole": compare(recs, whole, shift),
           "left_out": {s: len(v) for s, v in left_out.items()}, "gap_instants": len(gaps)}
    ev, victim = run["events"], run["victim"]
    if ev.get("restarted_from_usec") is not None:
        back_in = [ns for t, ns in run["fed"][victim].items() if t >= ev["restarted_from_usec"]]
        back = [t_ns for rec, t_ns in zip(recs, times, strict=True)
                if back_in and t_ns > min(back_in) and any(victim in s for s in rec["sources"])]
        out["back_after_s"] = (back[0] - min(back_in)) / 1e9 if back else None
    return out


def _near_keys(fed: dict[int, int], t: int) -> list[int]:
    """The device times fed for instant t (a sensor's frame within a third of a frame)."""
    keys = _sorted_keys(fed)
    i = int(np.searchsorted(keys, t))
    return [int(keys[j]) for j in (i - 1, i)
            if 0 <= j < len(keys) and abs(int(keys[j]) - t) <= FRAME_USEC // 3]


_KEYS: dict[int, np.ndarray] = {}


def _sorted_keys(fed: dict[int, int]) -> np.ndarray:
    k = _KEYS.get(id(fed))
    if k is None or len(k) != len(fed):
        k = _KEYS[id(fed)] = np.array(sorted(fed), np.int64)
    return k


# --- rows ------------------------------------------------------------------------------------


def _pct(x, q: float) -> float:
    return round(float(np.percentile(x, q)), 1) if len(x) else float("nan")


def _rows(label: str, run: dict, a: dict, steady: bool) -> list[dict]:
    limit = 50.0 + MAX_WAIT_MS
    stats = run["stats"] or {}
    lat = stats.get("latency_ms", {})
    ext = a["latency_ms"]
    p99 = lat.get("p99")
    rows = [
        {"name": f"{label}: latency p50 (fuser: last input published -> fused line written)",
         "value": lat.get("p50"), "unit": "ms"},
        {"name": f"{label}: latency p99 (fuser: last input published -> fused line written)",
         "value": p99, "unit": "ms", "target": f"<= {limit:.0f} (50 + --max-wait-ms)",
         "ok": p99 is not None and p99 <= limit,
         "note": f"{label}: {lat.get('instants')} instants timed by the fuser (--stats)"},
        {"name": f"{label}: latency p50 / p99 from outside (frame handed to its publisher -> "
                 "fused line read from stdout)", "value": f"{_pct(ext, 50)} / {_pct(ext, 99)}",
         "unit": "ms", "note": f"{label}: {len(ext)} fused lines timed from outside, max "
                               f"{_pct(ext, 100)} ms"},
        {"name": f"{label}: instants lost", "value": len(a["lost"]), "unit": "instants",
         "target": "0", "ok": not a["lost"],
         "note": f"{label}: {a['frames']} fused lines for the {a['span']} instants of the file "
                 f"fuse in their span ({a['before_first']} instants before the first line: "
                 f"start-up, not counted; {a['exact']['unmatched']} lines match no file instant); lost: "
                 f"{a['lost'][:8]}"},
    ]
    sensors = stats.get("sensors", {})
    not_fused = {s: v.get("late", 0) + v.get("missed", 0) for s, v in sensors.items()}
    rows.append({"name": f"{label}: sensor frames late or missed (fuser's counts)",
                 "value": sum(not_fused.values()), "unit": "frames",
                 "note": f"{label}: per sensor " + ", ".join(
                     f"{s}: received {v.get('received', 0)}, fused {v.get('used', 0)}, late "
                     f"{v.get('late', 0)}, missed {v.get('missed', 0)}, warm-up "
                     f"{v.get('warmup', 0)}, restarts {v.get('restarts', 0)}, offset "
                     f"{v.get('offset_usec')} us, by motion "
                     f"{(v.get('motion') or {}).get('offset_usec')} us (applied "
                     f"{(v.get('motion') or {}).get('applied_usec', 0)})"
                     for s, v in sorted(sensors.items()))})
    e, w = a["exact"], a["whole"]
    same = e["ids_same"] / e["compared"] if e["compared"] else 0.0
    best: dict[int, int] = {}
    for (live_id, _), n in e["pairs"].items():
        best[live_id] = max(best.get(live_id, 0), n)
    mapped = sum(best.values()) / e["compared"] if e["compared"] else 0.0
    top = sorted(((lid, fid) for (lid, fid), n in e["pairs"].items() if n == best[lid]))
    left = sum(a["left_out"].values())
    rows += [
        {"name": f"{label}: person-frames agreeing with one live-to-file id mapping", "value":
         round(100 * mapped, 2), "unit": "%",
         "note": f"{label}: the same people under a fixed renumbering (live -> file): "
                 + ", ".join(f"{lid}->{fid}" for lid, fid in top[:12])},
        {"name": f"{label}: person-frames with the file fuse's id", "value":
         round(100 * same, 2), "unit": "%", "target": "100", "ok": same == 1.0,
         "note": f"{label}: against `kinfuse fuse --rate 30 --lookahead 0` of exactly the frames the live "
                 f"fuser fused (its --stats' fused spans); {e['compared']} person-frames "
                 f"compared, {e['other_sources']} with other sources, {e['people_differ']} "
                 f"instants with another number of people, {e['unmatched']} lines without a "
                 "file instant"},
        {"name": f"{label}: max joint position difference from the file fuse",
         "value": round(e["max_diff_mm"], 2), "unit": "mm", "target": "<= 2",
         "ok": e["max_diff_mm"] <= 2.0,
         "note": f"{label}: the same person matched by nearest pelvis whatever the ids; "
                 f"{100 * e['within_2mm']:.2f}% of {e['compared']} person-frames within 2 mm, "
                 f"p99 {e['p99_diff_mm']:.2f} mm; live instants = file instants + "
                 f"{a['shift_usec']} us"},
        {"name": f"{label}: sensor frames not fused within the sensors' spans (late after "
                 "--max-wait-ms, missed, a restart's warm-up)", "value": left,
         "unit": "frames",
         "note": f"{label}: {left} frames (" + ", ".join(
             f"{k} {v}" for k, v in sorted(a["left_out"].items())) + f") on {a['gap_instants']} "
             f"instants; against a file fuse of the complete streams (those frames in) "
             f"{100 * w['within_2mm']:.2f}% of {w['compared']} person-frames within 2 mm, max "
             f"{w['max_diff_mm']:.1f} mm, {100 * w['ids_same'] / max(w['compared'], 1):.2f}% "
             f"with its id, {w['other_sources']} person-frames with other sources (the "
             "difference is those frames, and the smoothing re-converging after them)"},
    ]
    if "back_after_s" in a:
        back = a["back_after_s"]
        rows.append({"name": f"{label}: restarted sensor a source of fused people again after",
                     "value": round(back, 3) if back is not None else "never", "unit": "s",
                     "target": "<= 1", "ok": back is not None and back <= 1.0,
                     "note": f"{label}: from its first frame handed to the restarted publisher "
                             "to the first fused line with a person it is a source of"})
    for p in run["procs"]:
        if p.cpu_s is None or not p.wall_s or p.cpu_s != p.cpu_s:
            continue
        rows.append({"name": f"{label}: CPU, {p.name}", "value":
                     round(100 * p.cpu_s / p.wall_s, 1), "unit": "% of a core",
                     "note": f"{label}: {p.name} did not end on Ctrl-C: killed" if p.hung
                     else None})
    return rows


# --- the independent rigs (issue 20 item 1) --------------------------------------------------
# A publisher the project did not write (tests/indie_rig.py: the documented wire format over
# zenoh alone) plays a hardware-synchronised 2-sensor rig of 6 people walking, 30 Hz, timestamps
# 160 us apart, paced exactly, sensor1 silent for 3 s after 10 s; and the same with sensor1's
# frames handed over 200 ms late (--max-wait-ms 300). The live output (-o -, each line timed as
# it comes out) is compared frame by frame with `kinfuse fuse --lookahead 0` of the streams as
# published, from 10 s after the first frame: every instant, ids, joints within 2 mm.
RIGS = (("synchronised rig", 0, 50.0, 50.0), ("sensor1 handed over 200 ms late", 200_000, 300.0,
                                               250.0))
RIG_SECONDS = 20.0
COMPARE_FROM_S = 10.0


def rig_run(streams: dict[str, str], extrinsics: Path, late_usec: int, max_wait_ms: float,
            tmp: Path) -> dict:
    """One independent rig fused live: its lines with their times, frames handed over, stats."""
    from tests.indie_rig import compare_live_with_files, published_streams

    port = _free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    stats_path = tmp / "stats.json"
    fuser = Proc("fuse --subscribe", _kinfuse(
        "fuse", "--subscribe", "indie", "-e", extrinsics, "-o", "-", "--listen", endpoint,
        "--seconds", RIG_SECONDS + 2, "--max-wait-ms", max_wait_ms, "--stats", stats_path, "-q"),
        stdout=subprocess.PIPE)
    try:
        reader = LineReader(fuser.p.stdout)
        _wait_until(lambda: _listening(port), START_TIMEOUT_S, "the fuser to listen")
        args = [sys.executable, "-m", "tests.indie_rig", "--connect", endpoint, "--rig", "indie",
                "--silent", "sensor1=10:3", "--seconds", RIG_SECONDS]
        for sensor, path in streams.items():
            args += ["--stream", f"{sensor}={path}"]
        if late_usec:
            args += ["--late", f"sensor1={late_usec}"]
        pub = subprocess.run([str(a) for a in args], env=_env(), cwd=ROOT, capture_output=True,
                             timeout=RIG_SECONDS + 120, check=True)
        _wait_until(lambda: not fuser.alive(), 60, "the fuser's --seconds")
        fuser.stop()
        reader.thread.join(10)
    finally:
        fuser.stop(signal.SIGKILL, timeout=5)
    handed = {s: dict(map(tuple, v)) for s, v in json.loads(pub.stdout)["handed"].items()}
    files = tmp / "files.jsonl"
    subprocess.run(_kinfuse("fuse", *published_streams(streams, {s: list(v.items()) for s, v in
                                                                 handed.items()},
                                                        tmp / "published"),
                            "-e", extrinsics, "-o", files, "-q", "--lookahead", "0"),
                   check=True, env=_env(), timeout=1800)
    lines = [line for _, line in reader.lines]
    result = compare_live_with_files(lines, files.read_bytes().splitlines(), "sensor0",
                                     from_s=COMPARE_FROM_S)
    t0 = min(min(v) for v in handed.values())
    lat_all, lat_window = [], []
    for t_ns, line in reader.lines[1:]:
        rec = orjson.loads(line)
        got = [handed[s][d] for s, d in rec.get("device_usec", {}).items()
               if d in handed.get(s, {})]
        if not got:
            continue
        ms = (t_ns - max(got)) / 1e6
        lat_all.append(ms)
        if min(rec["device_usec"].values()) >= t0 + COMPARE_FROM_S * 1e6:
            lat_window.append(ms)
    return {"compare": result, "latency_all": np.array(lat_all),
            "latency_window": np.array(lat_window),
            "stats": json.loads(stats_path.read_text()) if stats_path.exists() else {},
            "cpu_s": fuser.cpu_s, "wall_s": fuser.wall_s}


def rig_rows(seeds=(0, 1, 2)) -> list[dict]:
    rows = []
    for label, late, max_wait, target in RIGS:
        results = []
        for seed in seeds:
            tmp = Path(tempfile.mkdtemp(prefix="bench_live_rig_"))
            try:
                d = tmp / "session"
                subprocess.run(_kinfuse("record", "--device", "sim", "--scene", "walk",
                                        "--sensors", 2, "--people", 6, "--seconds", RIG_SECONDS,
                                        "--seed", seed, "--no-depth", "-q", "-o", d),
                               check=True, env=_env(), timeout=1800)
                streams = {s: str(d / f"{s}.bodies.jsonl") for s in ("sensor0", "sensor1")}
                load = os.getloadavg()[0]
                r = rig_run(streams, d / "truth" / "extrinsics.json", late, max_wait, tmp)
                r["load"] = load
                results.append(r)
            finally:
                shutil.rmtree(tmp, ignore_errors=True)
        c = [r["compare"] for r in results]
        missing = sum(len(x["missing"]) for x in c)
        ids = sum(len(x["ids_differ"]) for x in c)
        worst_within = min(x["within_2mm"] for x in c)
        p99_window = [_pct(r["latency_window"], 99) for r in results]
        p99_all = [_pct(r["latency_all"], 99) for r in results]
        fuser_p99 = [r["stats"].get("latency_ms", {}).get("p99") for r in results]
        s1 = [r["stats"].get("sensors", {}).get("sensor1", {}) for r in results]
        per_seed = "; ".join(
            f"seed {seed}: {x['instants']} instants, {100 * x['within_2mm']:.1f}% within 2 mm, "
            f"max {x['max_mm']:.1f} mm, sensor1 by {(m.get('motion') or {}).get('mapping', '-')}"
            f" (applied {(m.get('motion') or {}).get('applied_usec', 0)} us, arrivals "
            f"{m.get('offset_usec')} us), rebuilds {r['stats'].get('rebuilds')} "
            f"({r['stats'].get('rebuild_s')} s), load "
            f"{r['load']:.1f}"
            for seed, x, m, r in zip(seeds, c, s1, results, strict=True))
        rows += [
            {"name": f"{label}: instants from {COMPARE_FROM_S:.0f} s missing / with other ids "
                     "than the file fuse", "value": f"{missing} / {ids}", "unit": "instants",
             "target": "0 / 0", "ok": missing == 0 and ids == 0,
             "note": f"{label}: {len(seeds)} seeds of `record --scene walk --sensors 2 --people 6 "
                     f"-s {RIG_SECONDS:.0f}`, --max-wait-ms {max_wait:g}; {per_seed}"},
            {"name": f"{label}: instants from {COMPARE_FROM_S:.0f} s within 2 mm of the file "
                     "fuse (every joint), worst seed", "value": round(100 * worst_within, 2),
             "unit": "%", "target": ">= 95", "ok": worst_within >= 0.95},
            {"name": f"{label}: latency p99 from {COMPARE_FROM_S:.0f} s (frame handed to the "
                     "publisher -> fused line on stdout), per seed",
             "value": " / ".join(str(x) for x in p99_window), "unit": "ms",
             "target": f"<= {target:g}", "ok": max(p99_window) <= target,
             "note": f"{label}: the whole run (start-up and the first correction included): "
                     f"p99 {' / '.join(str(x) for x in p99_all)} ms from outside, the fuser's "
                     f"own (last input published -> written) {fuser_p99} ms; p50 from "
                     f"{COMPARE_FROM_S:.0f} s "
                     f"{' / '.join(str(_pct(r['latency_window'], 50)) for r in results)} ms"},
        ]
    return rows


def run(quick: bool = False) -> list[dict]:
    seconds = 12.0 if quick else 60.0
    tmp = Path(tempfile.mkdtemp(prefix="bench_live_"))
    try:
        streams, ext = make_session(tmp / "session", seconds)
        ref = read_fused(file_fuse(streams, ext, tmp / "file.jsonl").read_bytes().splitlines())
        load = os.getloadavg()[0]
        steady = live_run(streams, ext, seconds, kill=False, tmp=tmp)
        rows = [{"name": "setup", "value": f"{SENSORS} publishers x {PEOPLE} people, 30 Hz, "
                 f"{seconds:.0f} s", "unit": "",
                 "note": "setup: one `kinfuse publish -` per sensor fed in real time, "
                 "`kinfuse fuse --subscribe -o - --listen tcp/127.0.0.1:<free port>` (the "
                 f"publishers --connect to it), --max-wait-ms {MAX_WAIT_MS:.0f}; CPU "
                 "percentages are over each process's whole life (start-up included); load "
                 f"average {load:.1f} at the start (a shared 2-core machine)"}]
        rows += _rows("steady", steady, analyse(steady, ref, streams, ext, tmp), steady=True)
        killed = live_run(streams, ext, seconds, kill=True, tmp=tmp)
        rows += _rows("one publisher killed and restarted", killed,
                      analyse(killed, ref, streams, ext, tmp),
                      steady=False)
        if not quick:  # 6 runs of 20 s: the full run's (the quick run's budget has no room)
            rows += rig_rows()
        return rows
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    if "--rigs" in sys.argv:  # the independent rigs alone
        for row in rig_rows():
            print(row)
    else:
        for row in run("--quick" in sys.argv):
            print(row)
