"""The assignment solver fuse uses: scipy's answer always, scipy.optimize imported only where
the assignment is a real choice (kinfuse.fuse.assign)."""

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
        if k % 3 == 0:  # people apart: each row's own column far cheaper (the shortcut's case)
            idx = rng.permutation(max(R, C))
            for r in range(min(R, C)):
                if R <= C:
                    A[r, idx[r]] = -1000.0 - r
                else:
                    A[idx[r], r] = -1000.0 - r
        for got, want in zip(linear_sum_assignment(A), scipy_lsa(A), strict=True):
            np.testing.assert_array_equal(got, want)


def test_bad_costs_are_refused_as_scipy_refuses_them():
    with pytest.raises(ValueError):
        linear_sum_assignment(np.array([[np.nan, 1.0]]))
    with pytest.raises(ValueError):
        linear_sum_assignment(np.zeros(3))


def test_the_shortcut_is_taken_where_it_is_no_choice_and_matches_scipy():
    """Rows (and, transposed, columns) whose minima are clear and distinct."""
    wide = np.array([[5.0, 900.0, 1.0, 700.0], [800.0, 2.0, 600.0, 650.0]])
    tall = wide.T.copy()
    for A in (wide, tall):
        got = linear_sum_assignment(A)
        for g, w in zip(got, scipy_lsa(A), strict=True):
            assert g.dtype == w.dtype
            np.testing.assert_array_equal(g, w)
    empty = linear_sum_assignment(np.zeros((0, 3)))
    assert [len(a) for a in empty] == [0, 0]


def _imports_scipy(cost: str) -> bool:
    code = ("import sys, kinfuse.fuse.assign as a, numpy as np; r = a.linear_sum_assignment("
            f"np.array({cost})); print('scipy.optimize' in sys.modules, r[1].tolist())")
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          check=True).stdout.split()[0] == "True"


def test_scipy_is_imported_only_for_a_real_choice():
    assert not _imports_scipy("[[1.0, 0.0], [0.0, 1.0]]")
    assert _imports_scipy("[[1.0, 2.0], [1.0, 5.0]]")  # both rows want column 0
    assert _imports_scipy("[[1.0, 1.0], [3.0, 0.0]]")  # a tie in row 0


def test_loading_it_does_not_import_scipy_optimize():
    code = ("import sys, kinfuse.fuse.assign as a, numpy as np; a.linear_sum_assignment("
            "np.eye(2)); print('scipy.optimize' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "False"


def test_feasible_pairs_are_those_of_the_full_solve():
    """Rows and columns with no feasible pair left out: the same feasible pairs as scipy's
    solve of the whole matrix (continuous costs: the optimum is unique)."""
    from kinfuse.fuse.assign import feasible_assignment

    rng = np.random.default_rng(1)
    for _ in range(3000):
        R, C = rng.integers(1, 10, 2)
        cost = rng.normal(300, 200, (R, C))
        feasible = rng.random((R, C)) < rng.uniform(0.1, 0.9)
        feasible[rng.random(R) < 0.3] = False  # tracks no body can be
        A = np.where(feasible, cost, 1e9)
        r, c = scipy_lsa(A)
        keep = feasible[r, c]
        got = feasible_assignment(A, feasible)
        np.testing.assert_array_equal(got[0], r[keep])
        np.testing.assert_array_equal(got[1], c[keep])


def test_a_track_no_body_can_be_is_no_choice():
    code = ("import sys, numpy as np; from kinfuse.fuse.assign import feasible_assignment as f;"
            "A = np.array([[1e9, -120.0, 1e9], [1e9, 1e9, 1e9], [-110.0, 1e9, 1e9]]);"
            "r, c = f(A, A < 1e9); print('scipy.optimize' in sys.modules, r.tolist(), c.tolist())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split(maxsplit=1)
    assert out == ["False", "[0, 2] [1, 0]\n"]
