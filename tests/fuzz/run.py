"""`python -m tests.fuzz.run [CASES_PER_TARGET] [TARGET...]`: the long fuzz run (`make fuzz`).

Prints one line per failing case (target, seed, what went wrong) and a count per target;
exits 1 when any case failed. The seed of a case reproduces it: `python -m tests.fuzz.run 1
TARGET --first SEED`. In-process targets (tests.fuzz.targets, tests.fuzz.families.IN_PROCESS)
run CASES_PER_TARGET cases each; process families (tests.fuzz.families.PROCESSES: a process
each, seconds a case) a third of that."""

from __future__ import annotations

import os
import random
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

from tests.fuzz.families import FUNCTIONS, IN_PROCESS, PROCESSES
from tests.fuzz.harness import check, clean_dir, environment_ok, run
from tests.fuzz.process import check_process, digest, inputs_of, run_process, snapshot
from tests.fuzz.targets import TARGETS, make_base

ALL_IN_PROCESS = {**TARGETS, **IN_PROCESS, **FUNCTIONS}
PROCESS_SHARE = 3  # a process family runs CASES_PER_TARGET // PROCESS_SHARE cases


def run_case(name: str, seed: int, base: dict, work: Path, time_bound_s: float = 30.0):
    """One case, run from inside `work`: a relative name a case writes to (`record --out ''`
    wrote a session into the repository) stays in it. Returns (result, what is wrong)."""
    rng = random.Random(f"{name}:{seed}")
    clean_dir(work)
    if name in PROCESSES:
        spec = PROCESSES[name](rng, base, work)
        inputs = inputs_of(spec.argv, spec.outputs) + ([spec.stdin] if spec.stdin else [])
        before, names = digest(inputs), snapshot(work)
        result = run_process(spec, work)
        new = sorted(snapshot(work) - names)
        return result, check_process(result, spec, before, digest(inputs), new)
    if name in FUNCTIONS:
        return _function_case(name, rng, base, work)
    made = ALL_IN_PROCESS[name](rng, base, work)
    argv, outputs = made[0], made[1]
    expect = made[2] if len(made) > 2 else None
    inputs = inputs_of(argv, outputs)
    before, names = digest(inputs), snapshot(work)
    cwd = os.getcwd()
    os.chdir(work)
    try:
        result = run(argv, time_bound_s)
    finally:
        os.chdir(cwd)
    bad = check(result, outputs)
    if expect is not None and result.exit_code not in expect and result.exception is None:
        bad.append(f"exit {result.exit_code}, expected {expect}: {result.output[-300:]!r}")
    after = digest(inputs)
    changed = [p for p in before if before[p] != after.get(p)]
    if changed:
        bad.append(f"inputs changed: {changed}")
    new = sorted(snapshot(work) - names)
    if [n for n in new if n.endswith(".partial")]:
        bad.append(f"partial files left: {new}")
    if result.exit_code not in (0, None) and [n for n in new if not n.startswith(".")]:
        # (a failed run's files: what check() does not already name)
        left = [n for n in new if Path(work / n).is_file()]
        if left:
            bad.append(f"failed run left {left}")
    return result, bad


def _function_case(name, rng, base, work):
    """A family that calls library decoders: any exception but a KinfuseError, or a numpy
    RuntimeWarning, fails it."""
    import warnings

    from tests.fuzz.harness import Result

    t0 = time.monotonic()
    exc = None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RuntimeWarning)
        try:
            FUNCTIONS[name](rng, base, work)
        except Exception as e:  # noqa: BLE001 - the case's finding
            exc = e
    seen = tuple(f"{w.category.__name__}: {w.message}" for w in caught
                 if issubclass(w.category, RuntimeWarning))
    result = Result([name], 0 if exc is None else None, "", exc, time.monotonic() - t0, seen)
    return result, check(result, [])


def cases(name: str, n: int) -> int:
    return max(1, n // PROCESS_SHARE) if name in PROCESSES else n


def main(argv: list[str]) -> int:
    environment_ok()
    n = int(argv[0]) if argv and argv[0].isdigit() else 300
    first = int(argv[argv.index("--first") + 1]) if "--first" in argv else 0
    names = [a for a in argv if not a.isdigit() and not a.startswith("--")] or \
        [*ALL_IN_PROCESS, *PROCESSES]
    failures = Counter()
    total = 0
    t_all = time.monotonic()
    with tempfile.TemporaryDirectory() as tmp:
        base = make_base(Path(tmp) / "base")
        work = Path(tmp) / "work"
        work.mkdir()
        for name in names:
            t0 = time.monotonic()
            codes = Counter()
            for seed in range(first, first + cases(name, n)):
                result, bad = run_case(name, seed, base, work)
                total += 1
                codes[result.exit_code] += 1
                if bad:
                    failures[name] += 1
                    print(f"FAIL {name}:{seed} {result.argv}\n  " + "\n  ".join(bad), flush=True)
            print(f"{name}: {cases(name, n)} cases, exits {dict(codes)}, {failures[name]} failed, "
                  f"{time.monotonic() - t0:.0f} s", flush=True)
    print(f"{total} cases, {sum(failures.values())} failed, {time.monotonic() - t_all:.0f} s")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
