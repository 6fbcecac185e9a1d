"""`make bench`: run every benchmarks/bench_*.py and write benchmarks/RESULTS.md.

Each module defines `run(quick: bool) -> list[dict]` with keys name, value, unit, and optionally
target (a string like ">= 20000") and ok (bool). Results are medians measured in this one run.
"""

from __future__ import annotations

import importlib
import os
import platform
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

HERE = Path(__file__).parent
RESULTS_DIR = HERE / "results"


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


def main(argv: list[str]) -> int:
    only = [a for a in argv if not a.startswith("-")]
    quick = "--quick" in argv
    modules = sorted(p.stem for p in HERE.glob("bench_*.py"))
    if only:
        modules = [m for m in modules if any(o in m for o in only)]
    RESULTS_DIR.mkdir(exist_ok=True)
    sections, failed = [], 0
    for name in modules:
        t0 = time.perf_counter()
        print(f"running {name} ...", flush=True)
        rows = importlib.import_module(f"benchmarks.{name}").run(quick=quick)
        for r in rows:
            failed += r.get("ok") is False
            print(f"  {r['name']}: {r['value']} {r['unit']}  {r.get('target', '')}"
                  f"{'' if r.get('ok', True) else '  FAIL'}", flush=True)
        sections.append((name, rows, time.perf_counter() - t0))
    stamp = f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC on {machine()}"
    for name, rows, seconds in sections:
        out = [f"## {name.removeprefix('bench_')}", "",
               f"Measured {stamp}; took {seconds:.0f} s.", "",
               "| measure | value | unit | target | pass |", "|---|---|---|---|---|"]
        for r in rows:
            ok = r.get("ok")
            out.append(f"| {r['name']} | {r['value']} | {r['unit']} | {r.get('target', '')} | "
                       f"{'' if ok is None else ('yes' if ok else 'NO')} |")
        out += [""] + [f"- {r['note']}" for r in rows if r.get("note")]
        (RESULTS_DIR / f"{name}.md").write_text("\n".join(out).rstrip() + "\n")
    parts = ["# Benchmark results", "",
             "Written by `make bench` (one section per benchmarks/bench_*.py; `python -m benchmarks.run NAME` "
             "re-runs one). Figures are medians of repeated runs within one run of that section; "
             "the machines are shared and noisy, so compare ratios measured together.", ""]
    parts += [p.read_text() for p in sorted(RESULTS_DIR.glob("bench_*.md"))]
    (HERE / "RESULTS.md").write_text("\n".join(parts))
    print(f"wrote {HERE / 'RESULTS.md'}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
