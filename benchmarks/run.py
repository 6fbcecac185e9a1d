"""`make bench` / `make bench-full`: run every benchmarks/bench_*.py and write benchmarks/RESULTS.md.

Each module defines `run(quick: bool) -> list[dict]` with keys name, value, unit, and optionally
target (a string like ">= 20000"), ok (bool: the target is met) and note. Results are medians
measured in this one run.

Two runs:
- `make bench` (`python -m benchmarks.run`): the quick run, `run(quick=True)`, sized to finish
  within 10 minutes on a 2-core machine like CI's.
- `make bench-full` (`python -m benchmarks.run --full`, or KINFUSE_BENCH_FULL=1): `run(quick=False)`,
  everything the issues' "Done when" figures need, however long it takes. A section can also ask
  `benchmarks.run.full_run()`, which reads KINFUSE_BENCH_FULL (set by --full for the sections).

Both print measurements; targets and whether they are met go to RESULTS.md, which keeps the
latest figures of each run apart and says, per section, which run and when they come from.
A missed target is a figure to read, not a failed command: the exit status is 0 unless a section
raises.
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
    "quick": ("`make bench`", "quick run: sized for 10 minutes on a 2-core machine"),
}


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
                     cpu: float | None = None, load: str | None = None) -> str:
    how, _ = RUNS[run]
    took = f"the section took {seconds:.0f} s"
    if cpu is not None:
        took += f" wall clock, {cpu:.0f} s CPU (load average {load} at its end)"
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
             "\"met\" says whether this run's figure meets it.", ""]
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
    for name in modules:
        t0, c0 = time.perf_counter(), cpu_seconds()
        print(f"running {name} ...", flush=True)
        rows = importlib.import_module(f"benchmarks.{name}").run(quick=not full)
        seconds, cpu = time.perf_counter() - t0, cpu_seconds() - c0
        for r in rows:
            print(f"  {r['name']}: {r['value']} {r['unit']}", flush=True)
        print(f"  ({seconds:.0f} s wall clock, {cpu:.0f} s CPU)", flush=True)
        (out_dir / f"{name}.md").write_text(
            section_markdown(name, rows, seconds, stamp, run, cpu, load_average()))
    path = write_results()
    print(f"wrote {path} ({time.perf_counter() - t_all:.0f} s wall clock, "
          f"{cpu_seconds() - cpu_all:.0f} s CPU in all; targets are in it)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
