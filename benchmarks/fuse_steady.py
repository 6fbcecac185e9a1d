"""Issue 20 item 3: is fusion at least as steady as the steadier sensor on real-like noise?

    python -m benchmarks.fuse_steady [--seconds S] [--seeds 1,2,3] [CONDITION...]

Real two-Kinect recordings of one person exercising showed fused wrists jittering more than the
steadier sensor's and fused limbs varying more than 1.1x its limbs; the simulator's basic noise
(white jitter, slowly drifting biases) did not. Each CONDITION is a simulator set-up with that
noise (kinfuse.record.sim.tracking.REAL_NOISE), on the real exercise rig (2 sensors ~45 degrees
apart, one person; `grazing`: the stands 80 degrees apart and the person side-on to sensor1):
basic, hetero, correlated, biased, noisy1, grazing, reallike (default: all). Per condition,
fused with the true extrinsics by the tracked matcher and scored against the truth:
- wrist and ankle jitter, per joint (left and right apart): the mean |second difference| of the
  joint over consecutive frames, fused over the steadier sensor's (the smaller of the sensors'
  figures for that joint), target <= 1.0;
- limb-length std, per bone (shins and forearms, left and right): the std over time of the
  length, fused over the steadier sensor's, target <= 1.1;
- MPJPE fused and per sensor (mm).
Per person and source over the frames the truth ties to that person (sensors' bodies through
the truth's sources; fused bodies through theirs). The worst seed against each target.
The rows go to benchmarks/results/full/bench_fuse_steady.md (a section of RESULTS.md).
"""

from __future__ import annotations

import shutil
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

CONDITIONS = {  # name -> (scene, tracking preset)
    "basic": ("exercise", "basic"),
    "hetero": ("exercise", "hetero"),
    "correlated": ("exercise", "correlated"),
    "biased": ("exercise", "biased"),
    "noisy1": ("exercise", "noisy1"),
    "grazing": ("grazing", "grazing"),
    "reallike": ("exercise", "reallike"),
}
JITTER_JOINTS = ("WRIST_LEFT", "WRIST_RIGHT", "ANKLE_LEFT", "ANKLE_RIGHT")
BONES = {"shin_left": ("KNEE_LEFT", "ANKLE_LEFT"), "shin_right": ("KNEE_RIGHT", "ANKLE_RIGHT"),
         "forearm_left": ("ELBOW_LEFT", "WRIST_LEFT"),
         "forearm_right": ("ELBOW_RIGHT", "WRIST_RIGHT")}
FRAME_USEC = 1e6 / 30


class _Series:
    """Per (source, person): time, positions and confidences of the joints that are scored."""

    def __init__(self, joint_set):
        self.js = joint_set
        self.rows: dict[tuple[str, int], list] = {}

    def add(self, source, person, t, pos, conf):
        self.rows.setdefault((source, person), []).append((t, pos, conf))

    def figures(self) -> dict[str, dict[str, float]]:
        """{metric: {source: value}}: jitter_<joint> (mm/frame^2), std_<bone> (mm), frame-
        weighted over people."""
        from kinfuse.skeleton import Confidence

        num: dict = {}
        den: dict = {}

        def put(metric, source, value, n):
            num[metric, source] = num.get((metric, source), 0.0) + value * n
            den[metric, source] = den.get((metric, source), 0) + n

        for (source, _), rows in self.rows.items():
            rows.sort(key=lambda r: r[0])
            t = np.array([r[0] for r in rows], float)
            X = np.stack([r[1] for r in rows])
            C = np.stack([r[2] for r in rows])
            ok = C > Confidence.NONE
            if len(t) >= 3:
                dt = np.diff(t)
                steady = (np.abs(dt[:-1] - FRAME_USEC) < 0.25 * FRAME_USEC) & (
                    np.abs(dt[1:] - FRAME_USEC) < 0.25 * FRAME_USEC)
                for name in JITTER_JOINTS:
                    j = self.js.index(name)
                    d2 = np.linalg.norm(X[2:, j] - 2 * X[1:-1, j] + X[:-2, j], axis=1)
                    use = steady & ok[2:, j] & ok[1:-1, j] & ok[:-2, j]
                    if use.sum():
                        put(f"jitter_{name.lower()}", source, float(d2[use].mean()), int(use.sum()))
            for bone, (a, b) in BONES.items():
                ia, ib = self.js.index(a), self.js.index(b)
                use = ok[:, ia] & ok[:, ib]
                if use.sum() >= 10:
                    L = np.linalg.norm(X[use, ia] - X[use, ib], axis=1)
                    put(f"std_{bone}", source, float(L.std()), int(use.sum()))
        out: dict[str, dict[str, float]] = {}
        for (metric, source), n in den.items():
            out.setdefault(metric, {})[source] = num[metric, source] / n
        return out


def steadiness(fused_path, session_dir) -> dict[str, dict]:
    """{metric: {"fused", "best" (the steadier sensor's), "ratio", "sensors": {s: value}}} of a
    fused file of a simulated session (truth in session_dir/truth)."""
    from kinfuse.geometry import apply_transform
    from kinfuse.io import open_stream
    from kinfuse.io.extrinsics import read_extrinsics
    from kinfuse.io.fused import FusedReader
    from kinfuse.io.truth import TruthReader

    d = Path(session_dir)
    ext = read_extrinsics(d / "truth" / "extrinsics.json")
    with TruthReader(d / "truth" / "people.jsonl") as truth:
        js = truth.joint_set
        frames = {tf.timestamp_usec: (tf.person_ids.tolist(), tf.sources) for tf in truth}
    series = _Series(js)
    times = np.array(sorted(frames))

    def nearest(t):
        k = int(np.clip(np.searchsorted(times, t), 1, len(times) - 1))
        best = times[k] if abs(times[k] - t) < abs(times[k - 1] - t) else times[k - 1]
        return frames[int(best)] if abs(best - t) <= FRAME_USEC / 2 else None

    with FusedReader(fused_path) as fused:
        for f in fused:
            tf = nearest(f.timestamp_usec)
            if tf is None:
                continue
            ids, sources = tf
            owner = {(s, b): pid for pid, src in zip(ids, sources, strict=True)
                     for s, b in src.items()}
            taken = set()
            for k, src in enumerate(f.sources):
                people = {owner.get((s, b)) for s, b, _ in src} - {None}
                if len(people) == 1:
                    pid = people.pop()
                    if pid not in taken:
                        taken.add(pid)
                        series.add("fused", pid, f.timestamp_usec, f.positions_mm[k],
                                   f.confidence[k])
    for path in sorted(d.glob("*.bodies.jsonl")):
        sensor = path.name.split(".")[0]
        T = ext.sensor_to_world[sensor]
        with open_stream(path, sensor=sensor) as stream:
            for f in stream:
                tf = nearest(f.timestamp_usec + stream.info.time_offset_usec)
                if tf is None or not f.n_bodies:
                    continue
                ids, sources = tf
                person_of = {src.get(sensor): pid for pid, src in zip(ids, sources, strict=True)}
                world = apply_transform(T, f.positions_mm)
                for k, bid in enumerate(f.ids.tolist()):
                    pid = person_of.get(bid)
                    if pid is not None:
                        series.add(sensor, pid, f.timestamp_usec, world[k], f.confidence[k])
    out = {}
    for metric, per in sorted(series.figures().items()):
        sensors = {s: v for s, v in per.items() if s != "fused"}
        if "fused" not in per or not sensors:
            continue
        best = min(sensors.values())
        out[metric] = {"fused": per["fused"], "best": best,
                       "ratio": per["fused"] / best if best > 0 else float("nan"),
                       "sensors": sensors}
    return out


def condition_rows(name: str, seconds: float, seeds: tuple[int, ...]) -> list[dict]:
    from benchmarks import bench_fuse
    from kinfuse.fuse import fuse_streams
    from kinfuse.score import score_fused

    scene, tracking = CONDITIONS[name]
    found: dict[str, list[dict]] = {}
    mpjpe = []
    tmp = Path(tempfile.mkdtemp(prefix=f"fuse_steady_{name}_"))
    try:
        for seed in seeds:
            d = tmp / str(seed)
            paths = bench_fuse._write_sim_session(scene, seconds, seed, d, tracking=tracking)
            out = d / "fused.jsonl"
            fuse_streams(paths, d / "truth" / "extrinsics.json", out, matcher="tracked")
            for metric, v in steadiness(out, d).items():
                found.setdefault(metric, []).append(v)
            f = score_fused(out, d)
            mpjpe.append((f["mpjpe_fused_mm"], f["mpjpe_single_per_sensor_mm"]))
            shutil.rmtree(d, ignore_errors=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    rows = []
    for metric, vals in found.items():
        worst = max(vals, key=lambda v: v["ratio"])
        target = 1.0 if metric.startswith("jitter") else 1.1
        rows.append({"condition": name, "metric": metric, "fused": worst["fused"],
                     "best": worst["best"], "ratio": worst["ratio"], "target": target,
                     "ok": worst["ratio"] <= target,
                     "sensors": worst["sensors"]})
    rows.append({"condition": name, "metric": "mpjpe", "mpjpe": mpjpe})
    return rows


def _table(rows: list[dict]) -> list[str]:
    metrics = [m for m in dict.fromkeys(r["metric"] for r in rows) if m != "mpjpe"]
    conds = list(dict.fromkeys(r["condition"] for r in rows))
    by = {(r["condition"], r["metric"]): r for r in rows}
    head = "| condition | " + " | ".join(m.replace("_", " ") for m in metrics) + \
        " | MPJPE fused (sensors), mm | all met |"
    lines = [head, "|" + "---|" * (len(metrics) + 3)]
    for c in conds:
        cells = []
        met = True
        for m in metrics:
            r = by.get((c, m))
            if r is None:
                cells.append("-")
                continue
            met &= r["ok"]
            cells.append(f"{r['ratio']:.2f} ({r['fused']:.1f}/{r['best']:.1f})"
                         + ("" if r["ok"] else " **no**"))
        mp = by[c, "mpjpe"]["mpjpe"]
        mtext = "; ".join(f"{f:.1f} ({', '.join(f'{v:.1f}' for v in s.values())})"
                          for f, s in mp)
        lines.append(f"| {c} | " + " | ".join(cells) + f" | {mtext} | {'yes' if met else 'no'} |")
    return lines


def main(argv: list[str]) -> int:
    from benchmarks.run import RESULTS_DIR, cpu_seconds, load_average, machine, write_results

    seconds, seeds, names = 30.0, (1, 2, 3), []
    it = iter(argv)
    for a in it:
        if a == "--seconds":
            seconds = float(next(it))
        elif a == "--seeds":
            seeds = tuple(int(s) for s in next(it).split(","))
        else:
            names.append(a)
    names = names or list(CONDITIONS)
    t0, c0 = time.perf_counter(), cpu_seconds()
    stamp = f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC on {machine()}"
    rows = []
    for name in names:
        rows += condition_rows(name, seconds, seeds)
        for line in _table([r for r in rows if r["condition"] == name])[2:]:
            print(line, flush=True)
    took = (f"{time.perf_counter() - t0:.0f} s wall clock, {cpu_seconds() - c0:.0f} s CPU "
            f"(load average {load_average()} at its end: the machine was shared)")
    lines = ["### fuse_steady", "",
             f"From `python -m benchmarks.fuse_steady --seconds {seconds:g} --seeds "
             f"{','.join(map(str, seeds))} {' '.join(names)}` (issue 20 item 3: fusion at least "
             f"as steady as the steadier sensor on real-like noise), measured {stamp}; {took}.",
             "", "Each cell: fused / the steadier sensor's figure, worst seed (fused and "
             "steadier sensor's value in brackets: jitter in mm/frame^2, limb-length std in "
             "mm). Targets: jitter <= 1.0, limb-length std <= 1.1. Conditions: "
             + "; ".join(f"{n} = scene {s}, tracking {t}" for n, (s, t) in CONDITIONS.items()
                         if n in names) + " (kinfuse/record/sim/tracking.py REAL_NOISE). MPJPE: "
             "per seed, fused (each sensor's own).", ""] + _table(rows)
    out_dir = RESULTS_DIR / "full"
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "bench_fuse_steady.md").write_text("\n".join(lines) + "\n")
    write_results()
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
