"""The bridges (issue 24): what --osc and --lsl cost a fuse, how soon a paced replay starts, and
how close the BVH skeleton's forward kinematics come to the fused joints, per joint.

- Cost: wall clock and CPU of the real `kinfuse fuse` on sample_data (20 s, 2 people, 600
  frames; fused with its truth/extrinsics.json; `make bench-full` also a simulated crowd: 20 s,
  3 sensors, 8 people) with `--speed 0`, alone and with `--osc` (to a receiver on 127.0.0.1
  that reads every datagram), `--lsl` (LSLAPICFG=examples/lsl_local.cfg) and both; rounds
  interleaved, medians, ratios to the plain fuse of the same rounds. And each bridge's send()
  per frame in this process, on the plain fuse's frames: what the fusing process pays.
- Replay: `--osc` at `--speed 4`: seconds from starting the command to the first bundle
  received, and the span of the bundles against the recording's 20 s / 4.
- BVH: `kinfuse export --to bvh` of the same fused file, read back with bvhio and run through
  its forward kinematics; per joint the median and p95 distance to the fused joint (mm), and the
  main joints pooled (the issue's bar: median <= 15, p95 <= 50).
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from benchmarks.run import quick_size

ROOT = Path(__file__).resolve().parent.parent
MAIN = ("PELVIS", "SPINE_CHEST", "NECK", "HEAD", "SHOULDER_LEFT", "ELBOW_LEFT", "WRIST_LEFT",
        "HIP_LEFT", "KNEE_LEFT", "ANKLE_LEFT", "SHOULDER_RIGHT", "ELBOW_RIGHT", "WRIST_RIGHT",
        "HIP_RIGHT", "KNEE_RIGHT", "ANKLE_RIGHT")


def _env() -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT), LSLAPICFG=str(ROOT / "examples" /
                                                               "lsl_local.cfg"))
    env.pop("KINFUSE_BENCH_FULL", None)
    return env


class _Receiver:
    """Every datagram on 127.0.0.1:<free port>, with the monotonic time it came."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.port = self.sock.getsockname()[1]
        self.times: list[float] = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        while not self.stop.is_set():
            try:
                self.sock.recv(70000)
                self.times.append(time.monotonic())
            except TimeoutError:
                pass

    def close(self):
        self.stop.set()
        self.thread.join()
        self.sock.close()


def _fuse(streams, out: Path, *extra) -> list[str]:
    truth = Path(streams[0]).parent / "truth" / "extrinsics.json"
    return [sys.executable, "-m", "kinfuse", "-q", "fuse", *streams, "-e", str(truth), "-o",
            str(out), *extra]


def _timed(cmd) -> tuple[float, float]:
    """(wall s, CPU s of the command and every process it waited for)."""
    import resource

    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, env=_env(), capture_output=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def _costs(streams, work: Path, rounds: int, what: str) -> list[dict]:
    rx = _Receiver()
    try:
        variants = {
            "plain": (),
            "--osc": ("--osc", f"127.0.0.1:{rx.port}", "--speed", "0"),
            "--lsl": ("--lsl", f"kinfuse-bench-{os.getpid()}", "--speed", "0"),
            "--osc --lsl": ("--osc", f"127.0.0.1:{rx.port}", "--lsl",
                            f"kinfuse-bench2-{os.getpid()}", "--speed", "0"),
        }
        walls: dict[str, list[float]] = {k: [] for k in variants}
        cpus: dict[str, list[float]] = {k: [] for k in variants}
        for _ in range(rounds):
            for name, extra in variants.items():
                wall, cpu = _timed(_fuse(streams, work / "f.jsonl", *extra))
                walls[name].append(wall)
                cpus[name].append(cpu)
    finally:
        rx.close()
    base, base_cpu = float(np.median(walls["plain"])), float(np.median(cpus["plain"]))
    rows = [{"name": f"fuse {what}, --speed 0: plain",
             "value": f"{base:.2f} / {base_cpu:.2f}", "unit": "s wall / s CPU",
             "note": f"medians of {rounds} interleaved rounds of the real command, start-up "
                     "included; CPU: the command and its reading and writing processes"}]
    for name in ("--osc", "--lsl", "--osc --lsl"):
        wall, cpu = float(np.median(walls[name])), float(np.median(cpus[name]))
        ratio, cpu_ratio = wall / base, cpu / base_cpu
        rows.append({"name": f"{what}: fuse {name} / plain fuse, wall clock",
                     "value": round(ratio, 3),
                     "unit": "x", "target": "<= 1.10", "ok": ratio <= 1.10,
                     "note": f"fuse {name}: {wall:.2f} s wall, {cpu:.2f} s CPU against "
                             f"{base:.2f} s, {base_cpu:.2f} s"})
        rows.append({"name": f"{what}: fuse {name} / plain fuse, CPU",
                     "value": round(cpu_ratio, 3),
                     "unit": "x", "target": "<= 1.10", "ok": cpu_ratio <= 1.10})
    return rows + _per_frame(work, what, Path(streams[0]).parent)


def _per_frame(work: Path, what: str, source: Path) -> list[dict]:
    """CPU per fused frame of each bridge's send(), in this process, on the frames of the plain
    fuse (what the fusing process spends on it)."""
    from kinfuse.bridges.lsl import LslBridge
    from kinfuse.bridges.osc import OscBridge
    from kinfuse.io.fused import FusedReader
    from kinfuse.skeleton import K4ABT32

    os.environ.setdefault("LSLAPICFG", _env()["LSLAPICFG"])
    with FusedReader(work / "f.jsonl") as r:
        frames = list(r)
    # what fusing costs a frame, in one process (no start-up, no reading or writing process)
    from kinfuse.fuse import fuse_streams

    streams = sorted(str(p) for p in source.glob("*.bodies.jsonl"))
    t0 = time.process_time()
    fuse_streams(streams, Path(streams[0]).parent / "truth" / "extrinsics.json",
                 work / "inproc.jsonl")
    fuse_us = (time.process_time() - t0) / len(frames) * 1e6
    rx = _Receiver()
    rows = [{"name": f"{what}: fuse CPU per frame, in one process", "value": round(fuse_us),
             "unit": "us CPU", "note": "fuse_streams in this process: the "
             "time check, reading, fusing and writing, no start-up"}]
    try:
        for name, make in (("OSC", lambda: OscBridge("127.0.0.1", rx.port, K4ABT32,
                                                       up=np.array([0, 0, 1.0]))),
                           ("LSL", lambda: LslBridge(f"kinfuse-bench3-{os.getpid()}", K4ABT32))):
            bridge = make()
            t0 = time.process_time()
            for f in frames:
                bridge.send(f)
            us = (time.process_time() - t0) / len(frames) * 1e6
            bridge.close()
            people = np.mean([f.n_people for f in frames])
            rows.append({"name": f"{what}: {name} send() per fused frame", "value": round(us),
                         "unit": "us CPU", "note": f"{len(frames)} frames, {people:.1f} people "
                         "a frame on average"})
            rows.append({"name": f"{what}: {name} send() / fuse, per frame",
                         "value": round(us / fuse_us, 4), "unit": "x", "target": "<= 0.10",
                         "ok": us / fuse_us <= 0.10, "note": "the bridge's steady cost on the "
                         "fusing process, start-up and the library's import aside"})
    finally:
        rx.close()
    return rows


def _replay(streams, work: Path, speed: float = 4.0) -> list[dict]:
    rx = _Receiver()
    try:
        t0 = time.monotonic()
        subprocess.run(_fuse(streams, work / "r.jsonl", "--osc", f"127.0.0.1:{rx.port}",
                             "--speed", f"{speed:g}"), check=True, env=_env(),
                       capture_output=True)
        time.sleep(0.3)  # the last datagrams into the receiver's list
    finally:
        rx.close()
    first = rx.times[0] - t0
    span = rx.times[-2] - rx.times[0]  # the last bundle is the end-of-run person_left one
    return [
        {"name": f"--osc --speed {speed:g}: first bundle after the command started",
         "value": round(first, 2), "unit": "s", "target": "<= 1.0", "ok": first <= 1.0,
         "note": "start-up, the time-offset check reading the streams' first 20 s and the 3-s "
                 "look-ahead of the first frames included"},
        {"name": f"--osc --speed {speed:g}: span of the frames' bundles", "value": round(span, 2),
         "unit": "s", "target": f"{19.97 / speed:.2f} (the recording's 19.97 s / {speed:g})"},
    ]


def _bvh(fused: Path, work: Path) -> list[dict]:
    import bvhio

    from kinfuse.bridges import tracks

    subprocess.run([sys.executable, "-m", "kinfuse", "-q", "export", str(fused), "--to", "bvh",
                    "-o", str(work / "bvh")], check=True, env=_env(), capture_output=True)
    grid = tracks.load(fused)
    names = grid.joint_set.joint_names
    errs = []
    for pid, person in grid.people.items():
        root = bvhio.readAsHierarchy(str(work / "bvh" / f"person-{pid}.bvh"))
        joints = {j.Name: j for j, _, _ in root.layout()}
        for f in range(len(person.ticks)):
            root.loadPose(f, recursive=True)
            got = np.array([list(joints[n].PositionWorld) for n in names])
            errs.append(np.linalg.norm(got - person.positions_mm[f], axis=1))
    e = np.array(errs)
    main = e[:, [names.index(n) for n in MAIN]]
    med, p95 = float(np.median(main)), float(np.percentile(main, 95))
    rows = [{"name": "BVH FK vs fused, main joints pooled: median", "value": round(med, 1),
             "unit": "mm", "target": "<= 15", "ok": med <= 15,
             "note": f"sample_data fused with the true extrinsics, {len(e)} person-frames of "
                     f"{len(grid.people)} people; bvhio's reading and forward kinematics"},
            {"name": "BVH FK vs fused, main joints pooled: p95", "value": round(p95, 1),
             "unit": "mm", "target": "<= 50", "ok": p95 <= 50}]
    for j, n in enumerate(names):
        rows.append({"name": f"BVH FK vs fused, {n}: median / p95",
                     "value": f"{np.median(e[:, j]):.1f} / {np.percentile(e[:, j], 95):.1f}",
                     "unit": "mm"})
    return rows


def run(quick: bool = True) -> list[dict]:
    rounds = int(quick_size("bench_bridges", "rounds", 2 if quick else 9))
    streams = sorted(str(p) for p in (ROOT / "sample_data").glob("*.bodies.jsonl"))
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        rows = _costs(streams, work, rounds, "sample_data (600 frames, 2 people)")
        if not quick:  # a crowd: 3 sensors, 8 people, 20 s; the fixed costs weigh less
            crowd = work / "crowd"
            subprocess.run([sys.executable, "-m", "kinfuse", "-q", "record", "--device", "sim",
                            "--scene", "crowd", "-s", "20", "--no-depth", "--no-ir", "-o",
                            str(crowd)], check=True, env=_env(), capture_output=True)
            rows += _costs(sorted(str(p) for p in crowd.glob("*.bodies.jsonl")), work, rounds,
                           "crowd (20 s, 3 sensors, 8 people)")
        rows += _replay(streams, work)
        subprocess.run(_fuse(streams, work / "fused.jsonl"), check=True, env=_env(),
                       capture_output=True)
        rows += _bvh(work / "fused.jsonl", work)
    return rows
