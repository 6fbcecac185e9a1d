"""fuse: quality on simulated sessions with ground truth (both matchers), and speed.

Quality bars (issue 5) on the simulator's `crowd` (3 sensors, 8 people) and `facing` (2 sensors
facing each other, 3 people) scenes (seeds 1-3, 60 s each, the worst seed against each bar;
--quick: seed 1, 20 s), each fused with the true extrinsics by both matchers and scored with
kinfuse.score (the code `inspect --truth` runs). The bars are the default `tracked` matcher's;
`paper` (frame-to-frame ids by design) is measured beside it for comparison.

Speed, JSONL in and out, 2 sensors x 6 people (synthetic rig, kinfuse.fuse.synthetic), pinned to
one core: fused frames/s in process CPU time (the machine is shared, so wall time mostly measures
the neighbours); the ratio to a loop that only parses the same inputs and writes the same outputs
with orjson (interleaved in the same run, medians), with how much of fuse its own reading and
writing take; peak memory (max RSS of a fresh process) for a 10-minute input against a 1-minute
one (after a warm-up run, so that compiling numba kernels is not what is measured).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import orjson

QUALITY_BARS = [
    ("duplicate_rate", "<=", 0.005, "%"),
    ("missed_rate", "<=", 0.01, "%"),
    ("wrong_merge_rate", "<=", 0.005, "%"),
    ("merge_recall", ">=", 0.98, "%"),
    ("id_switches_per_person_minute", "<=", 0.2, "per person-minute"),
    ("mpjpe_ratio", "<=", 0.65, "x single-sensor"),
]


def _ok(value, op, target):
    return value <= target if op == "<=" else value >= target


# --- speed -------------------------------------------------------------------------------------


def _baseline(inputs: list[Path], fused: Path, out: Path) -> float:
    """Seconds to parse every input line and write every output line with orjson only."""
    with open(fused, "rb") as f:
        header = f.readline()
        records = [orjson.loads(line) for line in f]
    files = [open(p, "rb") for p in inputs]
    t0 = time.process_time()
    with open(out, "wb") as o:
        o.write(header)
        for f in files:
            f.readline()
        for rec in records:
            for f in files:
                line = f.readline()
                if line:
                    orjson.loads(line)
            o.write(orjson.dumps(rec) + b"\n")
            o.flush()
    elapsed = time.process_time() - t0
    for f in files:
        f.close()
    return elapsed


def _stages(inputs: list[Path], fused: Path, out: Path) -> tuple[float, float]:
    """Seconds kinfuse's own reading (every input frame) and writing (every fused frame) take,
    the two ends of fuse that the orjson loop mirrors."""
    from kinfuse.io.bodies_jsonl import BodiesJsonlReader
    from kinfuse.io.fused import FusedJsonlWriter, FusedReader

    t0 = time.process_time()
    for p in inputs:
        with BodiesJsonlReader(p) as r:
            for _ in r:
                pass
    read = time.process_time() - t0
    with FusedReader(fused) as r:
        frames = list(r)
        info = r.info
    w = FusedJsonlWriter(out, info.joint_set, info.sensors)
    t0 = time.process_time()
    for f in frames:
        w.write(f)
    write = time.process_time() - t0
    w.commit()
    return read, write


def _fuse_once(inputs, extrinsics, out, matcher) -> tuple[float, int]:
    from kinfuse.fuse import fuse_streams

    t0 = time.process_time()
    summary = fuse_streams(inputs, extrinsics, out, matcher=matcher)
    return time.process_time() - t0, summary.frames


# VmHWM, not getrusage: ru_maxrss survives exec, so it would report the benchmark's own size.
_MEMORY_SCRIPT = """
import sys
from kinfuse.fuse import fuse_streams
d = sys.argv[1]
fuse_streams([d + '/s0.bodies.jsonl', d + '/s1.bodies.jsonl'], d + '/truth/extrinsics.json',
             d + '/fused.jsonl', matcher=sys.argv[2])
for line in open('/proc/self/status'):
    if line.startswith('VmHWM:'):
        print(int(line.split()[1]))
"""


def _peak_rss_kb(session: Path, matcher: str) -> int:
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    out = subprocess.run([sys.executable, "-c", _MEMORY_SCRIPT, str(session), matcher],
                         capture_output=True, text=True, check=True, env=env)
    return int(out.stdout.strip().splitlines()[-1])


def _one_core():
    """Pin this process to one core (the issue's "one core"; no second BLAS thread either);
    returns the affinity to restore."""
    allowed = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {max(allowed)})
    return allowed


def speed_rows(quick: bool) -> list[dict]:
    from kinfuse.fuse.synthetic import make_rig, write_session

    rows = []
    tmp = Path(tempfile.mkdtemp(prefix="bench_fuse_"))
    allowed = _one_core()
    try:
        rig = make_rig(2, 6, seed=7, room_mm=7000.0, fov_deg=120.0)
        short = tmp / "short"
        inputs = write_session(rig, short, 20.0 if quick else 60.0)
        ext = short / "truth" / "extrinsics.json"
        for matcher in ("tracked", "paper"):
            fused = short / f"fused_{matcher}.jsonl"
            fuse_t, base_t, read_t, write_t = [], [], [], []
            for _ in range(3 if quick else 5):
                dt, frames = _fuse_once(inputs, ext, fused, matcher)
                fuse_t.append(dt)
                base_t.append(_baseline(inputs, fused, short / "baseline.jsonl"))
                read, write = _stages(inputs, fused, short / "rewritten.jsonl")
                read_t.append(read)
                write_t.append(write)
            f_med, b_med, r_med, w_med = (sorted(x)[len(x) // 2]
                                          for x in (fuse_t, base_t, read_t, write_t))
            fps = frames / f_med
            ratio = f_med / b_med
            rows.append({"name": f"{matcher}: fused frames/s (2 sensors x 6 people, JSONL)",
                         "value": round(fps), "unit": "frames/s", "target": ">= 3000",
                         "ok": fps >= 3000})
            rows.append({"name": f"{matcher}: time vs orjson parse+write loop",
                         "value": round(ratio, 2), "unit": "x", "target": "<= 2.0",
                         "ok": ratio <= 2.0,
                         "note": f"{matcher}: fuse {f_med * 1e6 / frames:.0f} us/frame, "
                                 f"orjson loop {b_med * 1e6 / frames:.0f} us/frame; of fuse, "
                                 f"reading the inputs {r_med * 1e6 / frames:.0f}, writing the "
                                 f"output {w_med * 1e6 / frames:.0f}, the rest (sync, world, "
                                 f"filters, matching, flips, merge) "
                                 f"{(f_med - r_med - w_med) * 1e6 / frames:.0f}"})
        long = tmp / "long"
        write_session(rig, long, 120.0 if quick else 600.0)
        for matcher in ("tracked",) if quick else ("tracked", "paper"):
            _peak_rss_kb(short, matcher)  # compiles any kernel not in numba's cache yet
            small, big = _peak_rss_kb(short, matcher), _peak_rss_kb(long, matcher)
            ratio = big / small
            rows.append({"name": f"{matcher}: peak memory, {'2' if quick else '10'}-min vs "
                                 f"{'20 s' if quick else '1-min'} input",
                         "value": round(ratio, 3), "unit": "x", "target": "<= 1.2",
                         "ok": ratio <= 1.2,
                         "note": f"{matcher}: max RSS {small / 1024:.0f} MiB vs {big / 1024:.0f} MiB"})
    finally:
        os.sched_setaffinity(0, allowed)
        shutil.rmtree(tmp, ignore_errors=True)
    return rows


# --- quality -----------------------------------------------------------------------------------


def _write_sim_session(scene: str, seconds: float, seed: int, d: Path) -> list[Path]:
    """A simulated session on disk: one body stream per sensor, truth and true extrinsics."""
    from kinfuse.io.bodies_jsonl import BodiesJsonlWriter
    from kinfuse.io.extrinsics import write_extrinsics
    from kinfuse.io.truth import TruthWriter
    from kinfuse.record.sim import simulate

    sim = simulate(scene, seed=seed, seconds=seconds, depth=False)
    (d / "truth").mkdir(parents=True, exist_ok=True)
    paths = []
    for s in sim.sensor_ids:
        paths.append(d / f"{s}.bodies.jsonl")
        with BodiesJsonlWriter(paths[-1], s) as w:
            for f in sim.bodies(s):
                w.write(f)
    people = [int(p) for p in sim.truth[0].person_ids]
    with TruthWriter(d / "truth" / "people.jsonl", sim.sensor_ids, people) as w:
        for f in sim.truth:
            w.write(f)
    write_extrinsics(d / "truth" / "extrinsics.json", sim.extrinsics)
    return paths


SEEDS = (1, 2, 3)


def _worst(values: list[float], op: str) -> float:
    return max(values) if op == "<=" else min(values)


def quality_rows(quick: bool) -> list[dict]:
    """Per scene and matcher, each bar's worst value over the seeds (--quick: seed 1, 20 s)."""
    from kinfuse.fuse import fuse_streams
    from kinfuse.score import score_fused

    seconds = 20.0 if quick else 60.0
    seeds = SEEDS[:1] if quick else SEEDS
    rows = []
    tmp = Path(tempfile.mkdtemp(prefix="bench_fuse_q_"))
    try:
        for scene in ("crowd", "facing"):
            scores: dict[str, list[dict]] = {"tracked": [], "paper": []}
            n_sensors = 0
            for seed in seeds:
                d = tmp / f"{scene}_{seed}"
                paths = _write_sim_session(scene, seconds, seed, d)
                n_sensors = len(paths)
                for matcher, found in scores.items():
                    out = d / f"fused_{matcher}.jsonl"
                    fuse_streams(paths, d / "truth" / "extrinsics.json", out, matcher=matcher)
                    found.append(score_fused(out, d))
                shutil.rmtree(d, ignore_errors=True)
            for matcher, found in scores.items():
                where = (f"{scene} ({n_sensors} sensors, {seconds:.0f} s, "
                         f"{'seed' if len(seeds) == 1 else 'worst of seeds'} "
                         f"{','.join(map(str, seeds))}), {matcher}")
                for name, op, target, unit in QUALITY_BARS:
                    value = _worst([f[name] for f in found], op)
                    shown, goal = (value * 100, target * 100) if unit == "%" else (value, target)
                    rows.append({"name": f"{where}: {name}", "value": round(shown, 3),
                                 "unit": unit, "target": f"{op} {goal:g}",
                                 "ok": _ok(value, op, target)})
                worst = max(found, key=lambda f: f["mpjpe_ratio"])
                per_seed = "; ".join(
                    f"seed {seed}: {f['person_frames']} person-frames "
                    f"({f['multi_sensor_person_frames']} seen by several sensors), "
                    f"{f['id_switches']} id switches, MPJPE {f['mpjpe_fused_mm']:.1f} / "
                    f"{f['mpjpe_single_mm']:.1f} mm, flips repaired {f['flip_recall']:.1%} "
                    f"(precision {f['flip_precision']:.1%}), mirrored output "
                    f"{f['mirrored_rate']:.2%}" for seed, f in zip(seeds, found, strict=True))
                rows.append({"name": f"{where}: MPJPE fused / single-sensor (worst ratio)",
                             "value": f"{worst['mpjpe_fused_mm']:.1f} / "
                                      f"{worst['mpjpe_single_mm']:.1f}", "unit": "mm",
                             "note": f"{scene}, {matcher}: {per_seed}"})
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return rows


def run(quick: bool = False) -> list[dict]:
    return quality_rows(quick) + speed_rows(quick)


if __name__ == "__main__":
    for row in run("--quick" in sys.argv):
        print(row)
