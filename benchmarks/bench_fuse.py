"""fuse: quality on simulated sessions with ground truth (every matcher), and speed.

Quality (issues 5 and 10). Scenes: `exercise` (one person exercising in place, 2 sensors ~45 deg
apart), `stepback` (people walking backwards and forwards, turning in place), `facing` with 3
people (2 sensors facing each other) and `crowd` (3 sensors, 8 people); each fused with the true
extrinsics in two worlds, `floor` (the simulator's, z up) and `sensor` (the same poses with
sensor0's camera frame as the world: y down, what a calibration without a floor gives), by every
matcher: `tracked`, `paper` and, where fuse_streams has it, the paper's method as written
(`paper-exact`). Scored with kinfuse.score (what `inspect --truth` runs):
- mirrored_rate: % of fused person-frames closer to the left/right-swapped truth than to the
  truth (the note gives the same rate of each sensor's own bodies);
- MPJPE fused / single-sensor (mm), and tracked's over paper's (issue 10: tracked <= paper);
- shin_std_ratio, forearm_std_ratio: the fused limb length's std over time (per person, worse
  side) over the steadier sensor's (<= 1.1);
- jitter_ratio: mean |second difference| of wrists and ankles over consecutive frames, fused over
  the smoothest sensor's (< 1);
- ids: distinct fused ids against true people, and id switches.
Issue 5's bars (duplicates, misses, wrong merges, merge recall, id switches, MPJPE ratio) stay on
crowd and facing (floor world, tracked). `make bench` (quick): seed 1, 10 s per scene (its sizes
are in benchmarks/run.py QUICK); `make bench-full`: seeds 1-3, 60 s, the worst seed against each
bar.

Speed, JSONL in and out, 2 sensors x 6 people (synthetic rig, tests/synthetic.py), pinned to
one core: fused frames/s in process CPU time (the machine is shared, so wall time mostly measures
the neighbours); the ratio to the tight floor (benchmarks/orjson_loop.py: every input line parsed
with orjson, one line a frame written; interleaved in the same run, medians), with how much of
fuse its own reading and
writing take; the time check before fusing (kinfuse.fuse.offsets, a fixed cost per run: it reads
the first 20 s of every stream, kept for fusing) is measured on its own and left out of the per-frame figures;
peak memory (max RSS of a fresh process) for a 10-minute input against a 1-minute one (after a
warm-up run, so that compiling kernels is not what is measured).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.run import quick_size
from tests.support import write_body_streams

QUALITY_BARS = [
    ("duplicate_rate", "<=", 0.005, "%"),
    ("missed_rate", "<=", 0.01, "%"),
    ("wrong_merge_rate", "<=", 0.005, "%"),
    ("merge_recall", ">=", 0.98, "%"),
    ("id_switches_per_person_minute", "<=", 0.2, "per person-minute"),
    ("mpjpe_ratio", "<=", 0.65, "x single-sensor"),
]


# --- speed -------------------------------------------------------------------------------------


def _baseline(inputs: list[Path], out: Path) -> float:
    """CPU seconds of the tight floor (benchmarks/orjson_loop.py): every input line parsed with
    orjson, one line per frame of the first sensor written."""
    from benchmarks.orjson_loop import parse_and_write

    t0 = time.process_time()
    parse_and_write(inputs, out)
    return time.process_time() - t0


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


def _fuse_once(inputs, extrinsics, out, matcher, check_time=False) -> tuple[float, int]:
    from kinfuse.fuse import fuse_streams

    t0 = time.process_time()
    summary = fuse_streams(inputs, extrinsics, out, matcher=matcher, check_time=check_time)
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
    from tests.synthetic import make_rig, write_session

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
                base_t.append(_baseline(inputs, short / "baseline.jsonl"))
                read, write = _stages(inputs, fused, short / "rewritten.jsonl")
                read_t.append(read)
                write_t.append(write)
            checked = [_fuse_once(inputs, ext, fused, matcher, check_time=True)[0]
                       for _ in range(3)]
            f_med, b_med, r_med, w_med, c_med = (sorted(x)[len(x) // 2]
                                                 for x in (fuse_t, base_t, read_t, write_t, checked))
            rows.append({"name": f"{matcher}: time check before fusing (fixed cost per run)",
                         "value": round(max(c_med - f_med, 0.0), 3), "unit": "s",
                         "note": f"{matcher}: fuse with the check {c_med:.2f} s, without "
                                 f"{f_med:.2f} s ({frames} frames)"})
            fps = frames / f_med
            ratio = f_med / b_med
            rows.append({"name": f"{matcher}: fused frames/s (2 sensors x 6 people, JSONL)",
                         "value": round(fps), "unit": "frames/s", "target": ">= 3000",
                         "ok": fps >= 3000})
            rows.append({"name": f"{matcher}: time vs the orjson floor (parse, one line a frame)",
                         "value": round(ratio, 2), "unit": "x", "target": "<= 2.0",
                         "ok": ratio <= 2.0,
                         "note": f"{matcher}: fuse {f_med * 1e6 / frames:.0f} us/frame, "
                                 f"orjson floor {b_med * 1e6 / frames:.0f} us/frame; of fuse, "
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


def score_session(paths, d: Path, matchers, scores: dict) -> None:
    """Fuse a simulated session in both worlds with every matcher; append each score to
    scores[(world, matcher)]."""
    from kinfuse.fuse import fuse_streams
    from kinfuse.io.extrinsics import read_extrinsics
    from kinfuse.score import score_fused

    truth_ext = read_extrinsics(d / "truth" / "extrinsics.json")
    for world in WORLDS:
        ext = truth_ext if world == "floor" else sensor_world(
            truth_ext, paths[0].name.split(".")[0])
        for label, kw in matchers:
            out = d / f"fused_{world}_{label}.jsonl"
            summary = fuse_streams(paths, ext, out, **kw)
            f = score_fused(out, d)
            f["people_out"] = summary.people
            f["people_true"] = _true_people(d)
            scores.setdefault((world, label), []).append(f)


def _write_sim_session(scene: str, seconds: float, seed: int, d: Path, **options) -> list[Path]:
    """A simulated session on disk: one body stream per sensor, truth and true extrinsics."""
    from kinfuse.io.extrinsics import write_extrinsics
    from kinfuse.io.truth import TruthWriter
    from kinfuse.record.sim import simulate

    sim = simulate(scene, seed=seed, seconds=seconds, depth=False, **options)
    (d / "truth").mkdir(parents=True, exist_ok=True)
    paths = write_body_streams(sim, d)
    people = [int(p) for p in sim.truth[0].person_ids]
    with TruthWriter(d / "truth" / "people.jsonl", sim.sensor_ids, people) as w:
        for f in sim.truth:
            w.write(f)
    write_extrinsics(d / "truth" / "extrinsics.json", sim.extrinsics)
    return paths


def sensor_world(extrinsics, reference: str):
    """The same rig with `reference`'s camera frame (x right, y down, z forward) as the world:
    what a calibration without a floor gives. Scoring maps it back through the reference."""
    import numpy as np

    from kinfuse.io.extrinsics import Extrinsics

    to_ref = np.linalg.inv(extrinsics.sensor_to_world[reference])
    return Extrinsics({s: to_ref @ T for s, T in extrinsics.sensor_to_world.items()},
                      {"frame": "sensor", "units": "mm", "reference": reference})


# Scenes of issue 10 (people exercising in place, stepping back, two sensors facing each other
# with three people) and issue 5's crowd; scenes this simulator does not have are skipped.
SCENES = (("exercise", {}), ("stepback", {}), ("facing", {"people": 3}), ("crowd", {}))
WORLDS = ("floor", "sensor")
SEEDS = (1, 2, 3)
ISSUE10_BARS = [  # (figure, op, target, unit): the worst seed against each
    ("mirrored_rate", "<=", 0.01, "%"),
    ("shin_std_ratio", "<=", 1.1, "x steadier sensor"),
    ("forearm_std_ratio", "<=", 1.1, "x steadier sensor"),
    ("jitter_ratio", "<", 1.0, "x smoothest sensor"),
]


def _matchers():
    """(label, fuse_streams keywords) of every matcher variant this kinfuse has."""
    import inspect

    from kinfuse.fuse import fuse_streams

    found = [("tracked", {"matcher": "tracked"}), ("paper", {"matcher": "paper"})]
    if "paper_exact" in inspect.signature(fuse_streams).parameters:
        found.append(("paper-exact", {"matcher": "paper", "paper_exact": True}))
    return found


def _worst(values: list[float], op: str) -> float:
    return max(values) if op in ("<=", "<") else min(values)


def _ok(value, op, target):
    import math

    if isinstance(value, float) and math.isnan(value):
        return False
    return {"<=": value <= target, "<": value < target, ">=": value >= target}[op]


def _fmt_ids(f: dict) -> str:
    return f"{f['people_out']} ids for {f['people_true']} people, {f['id_switches']} switches"


def quality_rows(quick: bool) -> list[dict]:
    """Per scene, world and matcher, each bar's worst value over the seeds (quick: seed 1, 15 s;
    full: seeds 1-3, 60 s)."""
    from kinfuse.errors import UsageError

    seconds = quick_size("bench_fuse", "quality_seconds", 15.0) if quick else 60.0
    seeds = SEEDS[:1] if quick else SEEDS
    matchers = _matchers()
    rows = []
    tmp = Path(tempfile.mkdtemp(prefix="bench_fuse_q_"))
    try:
        for scene, options in SCENES:
            scores: dict[tuple[str, str], list[dict]] = {}
            n_sensors = 0
            try:
                for seed in seeds:
                    d = tmp / f"{scene}_{seed}"
                    paths = _write_sim_session(scene, seconds, seed, d, **options)
                    n_sensors = len(paths)
                    score_session(paths, d, matchers, scores)
                    shutil.rmtree(d, ignore_errors=True)
            except UsageError as e:  # a scene this simulator does not have
                rows.append({"name": f"{scene}: skipped", "value": "-", "unit": "",
                             "note": str(e)})
                continue
            rows += _scene_rows(scene, n_sensors, seconds, seeds, scores, matchers)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return rows


def _true_people(d: Path) -> int:
    from kinfuse.io.truth import TruthReader

    with TruthReader(d / "truth" / "people.jsonl") as r:
        return len(r.header.get("people", []))


def _scene_rows(scene, n_sensors, seconds, seeds, scores, matchers) -> list[dict]:
    rows = []
    seed_text = (f"{'seed' if len(seeds) == 1 else 'worst of seeds'} "
                 f"{','.join(map(str, seeds))}")
    for world in WORLDS:
        for label, _ in matchers:
            found = scores[world, label]
            where = f"{scene} ({n_sensors} sensors, {seconds:.0f} s, {seed_text}), {world} world, {label}"
            for name, op, target, unit in ISSUE10_BARS:
                value = _worst([f[name] for f in found], op)
                shown, goal = (value * 100, target * 100) if unit == "%" else (value, target)
                row = {"name": f"{where}: {name}", "value": round(shown, 3), "unit": unit}
                if label != "paper-exact":  # the paper as written is the baseline, not held to them
                    row.update(target=f"{op} {goal:g}", ok=_ok(value, op, target))
                rows.append(row)
            if world == "floor" and scene in ("crowd", "facing") and label == "tracked":
                for name, op, target, unit in QUALITY_BARS:  # issue 5's bars, as before
                    value = _worst([f[name] for f in found], op)
                    shown, goal = (value * 100, target * 100) if unit == "%" else (value, target)
                    rows.append({"name": f"{where}: {name}", "value": round(shown, 3),
                                 "unit": unit, "target": f"{op} {goal:g}",
                                 "ok": _ok(value, op, target)})
            per_seed = "; ".join(
                f"seed {seed}: MPJPE {f['mpjpe_fused_mm']:.2f} / {f['mpjpe_single_mm']:.1f} mm, "
                f"mirrored {f['mirrored_rate']:.2%} (sensors "
                + ", ".join(f"{v:.1%}" for v in f["mirrored_single_rate"].values())
                + f"), shin std {f['shin_std_ratio']:.2f}x, forearm {f['forearm_std_ratio']:.2f}x,"
                f" jitter {f['jitter_fused_mm']:.1f} mm ({f['jitter_ratio']:.2f}x), "
                f"relabelled {f['flip_precision']:.0%} right, {_fmt_ids(f)}"
                for seed, f in zip(seeds, found, strict=True))
            worst = max(found, key=lambda f: f["mpjpe_fused_mm"])
            rows.append({"name": f"{where}: MPJPE fused / single-sensor (worst seed)",
                         "value": f"{worst['mpjpe_fused_mm']:.1f} / {worst['mpjpe_single_mm']:.1f}",
                         "unit": "mm", "note": f"{scene}, {world}, {label}: {per_seed}"})
        if ("tracked" in dict(matchers)) and ("paper" in dict(matchers)):
            tracked = [f["mpjpe_fused_mm"] for f in scores[world, "tracked"]]
            paper = [f["mpjpe_fused_mm"] for f in scores[world, "paper"]]
            ratio = max(t / p for t, p in zip(tracked, paper, strict=True))
            # Four decimals: a tie within 0.05% reads 1.000 at three, next to "no".
            rows.append({"name": f"{scene} ({seed_text}), {world} world: tracked MPJPE / paper "
                                 "MPJPE (worst seed)", "value": round(ratio, 4), "unit": "x",
                         "target": "<= 1", "ok": ratio <= 1.0})
    return rows


MEANING = (
    "What the quality figures mean (kinfuse.score, as `inspect --truth` prints them): "
    "mirrored_rate, % of fused person-frames closer to the left/right-swapped truth than to the "
    "truth (the note gives each sensor's own rate: how often its tracker swaps); MPJPE, mean "
    "error of the confident joints (mm), fused / the sensors' own bodies placed with the true "
    "poses; tracked/paper MPJPE, the tracked matcher's over the paper matcher's on the same "
    "input (<= 1: tracked no less accurate); shin_std_ratio / forearm_std_ratio, the std over "
    "time of the fused limb's length (per person, the worse side) over the steadier sensor's "
    "(<= 1.1); jitter_ratio, the mean |second difference| of wrist and ankle positions over "
    "consecutive frames, fused over the smoothest sensor's (< 1); ids, distinct fused ids for "
    "the true people and id switches. Worlds: floor = the simulator's z-up world; sensor = the "
    "same poses with sensor0's camera frame (y down) as the world. paper-exact (the paper's "
    "method as written: no flip repair, plain weighted mean) is the baseline, shown without "
    "targets.")


def run(quick: bool = False) -> list[dict]:
    return ([{"name": "fuse quality: what the figures mean", "value": "-", "unit": "",
              "note": MEANING}] + quality_rows(quick) + speed_rows(quick))


if __name__ == "__main__":
    for row in run("--quick" in sys.argv):
        print(row)
