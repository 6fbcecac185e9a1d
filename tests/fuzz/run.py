"""`python -m tests.fuzz.run [CASES_PER_TARGET] [TARGET...]`: the long fuzz run (`make fuzz`).

Prints one line per failing case (target, seed, what went wrong) and a count per target;
exits 1 when any case failed. The seed of a case reproduces it: `--seed TARGET:SEED`."""

from __future__ import annotations

import os
import random
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

from tests.fuzz.harness import check, clean_dir, environment_ok, run
from tests.fuzz.targets import TARGETS, make_base


def run_case(name: str, seed: int, base: dict, work: Path, time_bound_s: float = 30.0):
    """One case, run from inside `work`: a relative name a case writes to (`record --out ''`
    wrote a session into the repository) stays in it."""
    rng = random.Random(f"{name}:{seed}")
    clean_dir(work)
    argv, outputs = TARGETS[name](rng, base, work)
    cwd = os.getcwd()
    os.chdir(work)
    try:
        result = run(argv, time_bound_s)
    finally:
        os.chdir(cwd)
    return result, check(result, outputs)


def main(argv: list[str]) -> int:
    environment_ok()
    n = int(argv[0]) if argv and argv[0].isdigit() else 300
    names = [a for a in argv if not a.isdigit()] or list(TARGETS)
    failures = Counter()
    total = 0
    with tempfile.TemporaryDirectory() as tmp:
        base = make_base(Path(tmp) / "base")
        work = Path(tmp) / "work"
        work.mkdir()
        for name in names:
            t0 = time.monotonic()
            codes = Counter()
            for seed in range(n):
                result, bad = run_case(name, seed, base, work)
                total += 1
                codes[result.exit_code] += 1
                if bad:
                    failures[name] += 1
                    print(f"FAIL {name}:{seed} {result.argv}\n  " + "\n  ".join(bad), flush=True)
            print(f"{name}: {n} cases, exits {dict(codes)}, {failures[name]} failed, "
                  f"{time.monotonic() - t0:.0f} s", flush=True)
    print(f"{total} cases, {sum(failures.values())} failed")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
