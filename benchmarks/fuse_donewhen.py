"""Issue 10's "done when" table alone: bench_fuse's quality rows for chosen scenes, also with the
simulator's realistic tracking model (whole-track flips, ghosts, id swaps and restarts).

    python -m benchmarks.fuse_donewhen [--seconds S] [--seeds 1,2,3] SCENE...

SCENE: exercise, stepback, facing, crowd, exercise2, standing, paper, each optionally with
`-realistic` (e.g. facing-realistic). Each scene's rows go to
benchmarks/results/full/bench_fuse_donewhen_<scene>.md (a section of RESULTS.md, rewritten here),
the same figures, bars and worst-seed rule as bench_fuse's full run (60 s, seeds 1-3 unless
given), without its speed part. Scenes run one after another: start one process per scene to use
more cores.
"""

from __future__ import annotations

import shutil
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

from benchmarks import bench_fuse
from benchmarks.run import RESULTS_DIR, cpu_seconds, load_average, machine, write_results

PEOPLE = {"facing": 3}  # as bench_fuse.SCENES


def scene_rows(label: str, seconds: float, seeds: tuple[int, ...]) -> list[dict]:

    scene, _, realism = label.partition("-")
    options = {"people": PEOPLE[scene]} if scene in PEOPLE else {}
    if realism:
        options["tracking"] = realism
    matchers = bench_fuse._matchers()
    scores: dict = {}
    n_sensors = 0
    tmp = Path(tempfile.mkdtemp(prefix=f"fuse_donewhen_{label}_"))
    try:
        for seed in seeds:
            d = tmp / str(seed)
            paths = bench_fuse._write_sim_session(scene, seconds, seed, d, **options)
            n_sensors = len(paths)
            bench_fuse.score_session(paths, d, matchers, scores)
            shutil.rmtree(d, ignore_errors=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return bench_fuse._scene_rows(label, n_sensors, seconds, seeds, scores, matchers)


def main(argv: list[str]) -> int:
    seconds, seeds, scenes = 60.0, bench_fuse.SEEDS, []
    it = iter(argv)
    for a in it:
        if a == "--seconds":
            seconds = float(next(it))
        elif a == "--seeds":
            seeds = tuple(int(s) for s in next(it).split(","))
        else:
            scenes.append(a)
    out_dir = RESULTS_DIR / "full"
    out_dir.mkdir(parents=True, exist_ok=True)
    for label in scenes:
        t0, c0 = time.perf_counter(), cpu_seconds()
        stamp = f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC on {machine()}"
        rows = scene_rows(label, seconds, seeds)
        took = (f"{time.perf_counter() - t0:.0f} s wall clock, {cpu_seconds() - c0:.0f} s CPU "
                f"(load average {load_average()} at its end: the machine was shared)")
        lines = [f"### fuse_donewhen_{label}", "",
                 f"From `python -m benchmarks.fuse_donewhen --seconds {seconds:g} --seeds "
                 f"{','.join(map(str, seeds))} {label}` (issue 10's done-when table, bench_fuse's "
                 f"quality rows and bars), measured {stamp}; {took}.", "",
                 "| measure | value | unit | target | met |", "|---|---|---|---|---|"]
        for r in rows:
            met = "" if r.get("ok") is None else ("yes" if r["ok"] else "no")
            lines.append(f"| {r['name']} | {r['value']} | {r['unit']} | {r.get('target', '')} "
                         f"| {met} |")
            print(f"  {r['name']}: {r['value']} {r['unit']}", flush=True)
        lines += [""] + [f"- {r['note']}" for r in rows if r.get("note")]
        (out_dir / f"bench_fuse_donewhen_{label}.md").write_text("\n".join(lines) + "\n")
    write_results()
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
