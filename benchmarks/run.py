"""`make bench` / `make bench-full`: run every benchmarks/bench_*.py and write benchmarks/RESULTS.md.

Each module defines `run(quick: bool) -> list[dict]` with keys name, value, unit, and optionally
target (a string like ">= 20000"), ok (bool: the target is met) and note. Results are medians
measured in this one run.

Two runs:
- `make bench` (`python -m benchmarks.run`): the quick run, `run(quick=True)`, sized to finish
  within 12 minutes on a 2-core machine like CI's.
- `make bench-full` (`python -m benchmarks.run --full`, or KINFUSE_BENCH_FULL=1): `run(quick=False)`,
  everything the issues' "Done when" figures need, however long it takes. A section can also ask
  `benchmarks.run.full_run()`, which reads KINFUSE_BENCH_FULL (set by --full for the sections).

Both print measurements; targets and whether they are met go to RESULTS.md, which keeps the
latest figures of each run apart and says, per section, which run and when they come from.
A missed target is a figure to read, not a failed command: the exit status is 0 unless a section
raises.

The quick run's 12 minutes are shared out in QUICK_BUDGET_S (CPU seconds per section, on an idle
2-core machine); a section reads its quick sizes with `quick_size(section, key, default)` from
QUICK, so that the run's whole budget is set here, in one place. A section not listed gets
DEFAULT_BUDGET_S and a line saying so: give it its share here. Simulated scenes that several
sections need are made once per run (`simulated`).
"""

from __future__ import annotations

import importlib
import os
import platform
import resource
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

HERE = Path(__file__).parent
RESULTS_DIR = HERE / "results"
FULL_ENV = "KINFUSE_BENCH_FULL"
RUNS = {  # results subfolder -> how the run is started and what it is for
    "full": ("`make bench-full`", "full run: every figure the issues' \"Done when\" lists"),
    "quick": ("`make bench`", "quick run: sized for 12 minutes on a 2-core machine"),
}


# `make bench`: 12 minutes on a 2-core machine like CI's (10 until the batch, bridges, uncertainty
# and surfaces sections came, ~120 s CPU more between them)
QUICK_TOTAL_S = 720
DEFAULT_BUDGET_S = 30
QUICK_BUDGET_S = {  # CPU seconds per section in the quick run; they sum to under QUICK_TOTAL_S
    "bench_batch": 20,  # 2 sessions of 20 s (4 measured 39 s CPU at load 9.7)
    # 8 fuses of sample_data (~1 s CPU each), a paced replay, a BVH export read back (~20 s
    # CPU at load 12); its 20 s came from bench_fuse (150 -> 130: it measured 113)
    "bench_bridges": 20,
    # (measured 2026-12-17 at load average 10: calibrate 112, fuse 113, icp 66, sim 28, io 12)
    "bench_calibrate": 120,
    "bench_camera": 5,
    "bench_fuse": 130,
    "bench_icp": 70,
    "bench_io": 30,
    "bench_live": 30,
    "bench_mkv": 5,
    "bench_record": 15,
    "bench_sim": 35,
    "bench_startup": 100,
    "bench_uncertainty": 60,  # measured 2026-12-25 at load 12: 52 s (5 scenes, 10 calibrations)
    "bench_surfaces": 20,  # one display scene seed, fused 4 times (~19 s CPU at load 10)
}
QUICK: dict[str, dict[str, float]] = {  # the quick run's sizes (the full run's are the sections')
    # depth scenes at 1 frame/s for 20 s (rendering depth is ~0.17 s CPU a sensor-frame); the
    # walk of the skeleton figures is the 40-s one the JSONL timing needs, made once
    "bench_calibrate": {"depth_seconds": 20.0, "depth_fps": 1.0, "walk_seconds": 40.0},
    # 10 s per quality scene: scoring is ~45 % of the section's quality part, simulating ~20 %
    "bench_fuse": {"quality_seconds": 10.0},
    # a fresh process is ~1 s of CPU: medians of 3 start-ups, 2 imports and 2 layout rounds
    "bench_startup": {"repeats": 3, "import_repeats": 2, "warm_repeats": 2, "layout_repeats": 2},
}


def quick_size(section: str, key: str, default):
    """The quick run's size `key` of `section` (QUICK here), else the section's own default."""
    return QUICK.get(section, {}).get(key, default)


_SIMULATED: dict = {}
_SIMULATED_KEEP = 12  # the quick run's depth scenes are 60-120 MB each; a few hundred MB in all


def simulated(scene: str, **options):
    """kinfuse.record.sim.simulate(scene, **options), made once per run for each set of
    arguments: the sections that need the same scene share it (the simulator is deterministic
    for a seed, so the figures are the same as from a fresh one). Treat the result as read-only."""
    from kinfuse.record.sim.simulate import simulate

    key = (scene, tuple(sorted(options.items())))
    if key not in _SIMULATED:
        while len(_SIMULATED) >= _SIMULATED_KEEP:
            _SIMULATED.pop(next(iter(_SIMULATED)))
        _SIMULATED[key] = simulate(scene, **options)
    else:
        _SIMULATED[key] = _SIMULATED.pop(key)  # most recently used last
    return _SIMULATED[key]


def full_run() -> bool:
    """True when this is `make bench-full` (KINFUSE_BENCH_FULL=1, or run.py --full)."""
    return os.environ.get(FULL_ENV, "").strip().lower() in ("1", "true", "yes", "on")


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem_gb = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return f"{cpu}, {os.cpu_count()} cores, {mem_gb:.0f} GiB, Python {platform.python_version()}"


def _met(row: dict) -> str:
    ok = row.get("ok")
    return "" if ok is None else ("yes" if ok else "no")


def cpu_seconds() -> float:
    """CPU time of this process (all threads) and of the subprocesses it waited for: on a shared
    machine the wall clock says how busy the others were; this says what the section costs."""
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + children.ru_utime + children.ru_stime


def load_average() -> str:
    try:
        return f"{os.getloadavg()[0]:.1f}"
    except OSError:
        return "?"


def section_markdown(name: str, rows: list[dict], seconds: float, stamp: str, run: str,
                     cpu: float | None = None, load: str | None = None,
                     budget: float | None = None) -> str:
    how, _ = RUNS[run]
    took = f"the section took {seconds:.0f} s"
    if cpu is not None:
        took += f" wall clock, {cpu:.0f} s CPU (load average {load} at its end)"
    if budget is not None:
        took += f"; its quick-run budget is {budget:g} s CPU"
    out = [f"### {name.removeprefix('bench_')}", "",
           f"From {how} ({run} run), measured {stamp}; {took}.", "",
           "| measure | value | unit | target | met |", "|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['name']} | {r['value']} | {r['unit']} | {r.get('target', '')} | {_met(r)} |")
    out += [""] + [f"- {r['note']}" for r in rows if r.get("note")]
    return "\n".join(out).rstrip() + "\n"


def write_results() -> Path:
    parts = ["# Benchmark results", "",
             "Written by `make bench` (quick run) and `make bench-full` (full run); each keeps its "
             "own latest figures below, and each section says which run and when it was measured. "
             "`python -m benchmarks.run [--full] NAME` re-runs one section. Figures are medians of "
             "repeated runs within one run of that section; the machines are shared and noisy, so "
             "compare ratios measured together. The target column is the issue's target; "
             "\"met\" says whether this run's figure meets it. The quick run is sized in "
             "benchmarks/run.py (QUICK: its sizes; QUICK_BUDGET_S: each section's share of its "
             "12 minutes, in CPU seconds).", ""]
    decisions = HERE / "DECISIONS.md"  # decisions taken on these figures, kept across runs
    if decisions.exists():
        parts += [decisions.read_text().rstrip(), ""]
    for run, (how, what) in RUNS.items():
        files = sorted((RESULTS_DIR / run).glob("bench_*.md"))
        parts += [f"## {how}: {what}", ""]
        parts += [p.read_text() for p in files] if files else ["Not run yet.", ""]
    path = HERE / "RESULTS.md"
    path.write_text("\n".join(parts).rstrip() + "\n")
    return path


def main(argv: list[str]) -> int:
    only = [a for a in argv if not a.startswith("-")]
    full = "--full" in argv or full_run()
    if full:  # the sections read it through full_run(), also when started with --full
        os.environ[FULL_ENV] = "1"
    run = "full" if full else "quick"
    modules = sorted(p.stem for p in HERE.glob("bench_*.py"))
    if only:
        modules = [m for m in modules if any(o in m for o in only)]
    out_dir = RESULTS_DIR / run
    out_dir.mkdir(parents=True, exist_ok=True)
    print(f"{RUNS[run][0]}: {len(modules)} sections ({RUNS[run][1]})", flush=True)
    stamp = f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC on {machine()}"
    t_all, cpu_all = time.perf_counter(), cpu_seconds()
    times = []
    for name in modules:
        t0, c0 = time.perf_counter(), cpu_seconds()
        budget = None if full else QUICK_BUDGET_S.get(name)
        print(f"running {name} ..." + (f" (quick budget {budget} s CPU)" if budget else ""),
              flush=True)
        if not full and budget is None:
            print(f"  {name} has no quick budget in benchmarks/run.py QUICK_BUDGET_S: "
                  f"{DEFAULT_BUDGET_S} s assumed", flush=True)
        rows = importlib.import_module(f"benchmarks.{name}").run(quick=not full)
        seconds, cpu = time.perf_counter() - t0, cpu_seconds() - c0
        for r in rows:
            print(f"  {r['name']}: {r['value']} {r['unit']}", flush=True)
        print(f"  ({seconds:.0f} s wall clock, {cpu:.0f} s CPU, load average "
              f"{load_average()})", flush=True)
        times.append((name, seconds, cpu, budget or DEFAULT_BUDGET_S))
        (out_dir / f"{name}.md").write_text(
            section_markdown(name, rows, seconds, stamp, run, cpu, load_average(),
                             None if full else budget or DEFAULT_BUDGET_S))
    _SIMULATED.clear()
    path = write_results()
    total, cpu_total = time.perf_counter() - t_all, cpu_seconds() - cpu_all
    print("per section (wall s / CPU s" + ("" if full else " / quick budget CPU s") + "): "
          + ", ".join(f"{n.removeprefix('bench_')} {w:.0f}/{c:.0f}" + ("" if full else f"/{b}")
                      for n, w, c, b in times))
    print(f"wrote {path} ({total:.0f} s wall clock, {cpu_total:.0f} s CPU in all, load average "
          f"{load_average()}; targets are in it)")
    if not full and cpu_total > QUICK_TOTAL_S:
        print(f"the quick run took {cpu_total:.0f} s CPU, over its {QUICK_TOTAL_S} s: "
              "shrink the sections over their budget (QUICK in benchmarks/run.py)")
    return 0


if __name__ == "__main__":
    # through the package's module, so that the sections' `from benchmarks.run import ...` see
    # the same QUICK and the same scenes made once (not a second copy of this file)
    from benchmarks import run as _run

    sys.exit(_run.main(sys.argv[1:]))
