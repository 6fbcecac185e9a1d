"""The fast slice of the fuzz suite (`make test`); `make fuzz` runs the long one
(`python -m tests.fuzz.run`). Per in-process target, KINFUSE_FUZZ_CASES seeded cases (default
12) through the CLI's entry point; per process family (signals at chosen moments, stalled and
closed pipes, endless inputs: tests.fuzz.families) a third of that as real processes. Each case:
no traceback, no numpy warning, exit 0/1/2 (or the signal's), no hang, inputs unchanged, nothing
left by a failed run, no child process left, and for processes a tree under 1 GB. A failing
case prints its target:seed, which reproduces it."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from tests.fuzz.families import PROCESSES
from tests.fuzz.harness import environment_ok
from tests.fuzz.run import ALL_IN_PROCESS, cases, run_case
from tests.fuzz.targets import make_base

CASES = int(os.environ.get("KINFUSE_FUZZ_CASES", "12"))


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    environment_ok()
    return make_base(tmp_path_factory.mktemp("fuzz_base"))


@pytest.mark.parametrize("target", sorted(ALL_IN_PROCESS) + sorted(PROCESSES))
def test_fuzz_slice(base, tmp_path, target):
    work = Path(tmp_path)
    failures = []
    for seed in range(cases(target, CASES)):
        result, bad = run_case(target, seed, base, work)
        if bad:
            failures.append(f"{target}:{seed} {result.argv[:3]}... " + "; ".join(bad))
    assert not failures, "\n".join(failures)
