"""The assignment solver fuse uses: scipy's own, without importing scipy.optimize."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment as scipy_lsa

from kinfuse.fuse.assign import linear_sum_assignment


def test_same_assignment_as_scipy_on_rectangular_tied_and_forbidden_costs():
    rng = np.random.default_rng(0)
    for k in range(2000):
        R, C = rng.integers(0, 13, 2)
        A = rng.integers(0, 4, (R, C)).astype(float) if k % 2 else rng.normal(500, 300, (R, C))
        A[rng.random((R, C)) < 0.3] = 1e9
        for got, want in zip(linear_sum_assignment(A), scipy_lsa(A), strict=True):
            np.testing.assert_array_equal(got, want)


def test_bad_costs_are_refused_as_scipy_refuses_them():
    with pytest.raises(ValueError):
        linear_sum_assignment(np.array([[np.nan, 1.0]]))
    with pytest.raises(ValueError):
        linear_sum_assignment(np.zeros(3))


def test_loading_it_does_not_import_scipy_optimize():
    code = ("import sys, kinfuse.fuse.assign as a, numpy as np; a.linear_sum_assignment("
            "np.eye(2)); print('scipy.optimize' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "False"
