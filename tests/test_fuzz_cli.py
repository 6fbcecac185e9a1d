"""The fast slice of the fuzz suite (`make test`); `make fuzz` runs the long one
(`python -m tests.fuzz.run`). Per target, KINFUSE_FUZZ_CASES seeded cases (default 12) through
the CLI's entry point in process: no traceback, exit 0/1/2, no hang, no output left by a failed
run. A failing case prints its target:seed, which reproduces it."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from tests.fuzz.harness import environment_ok
from tests.fuzz.run import run_case
from tests.fuzz.targets import TARGETS, make_base

CASES = int(os.environ.get("KINFUSE_FUZZ_CASES", "12"))


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    environment_ok()
    return make_base(tmp_path_factory.mktemp("fuzz_base"))


@pytest.mark.parametrize("target", sorted(TARGETS))
def test_fuzz_slice(base, tmp_path, target):
    work = Path(tmp_path)
    failures = []
    for seed in range(CASES):
        result, bad = run_case(target, seed, base, work)
        if bad:
            failures.append(f"{target}:{seed} {result.argv[:3]}... " + "; ".join(bad))
    assert not failures, "\n".join(failures)
