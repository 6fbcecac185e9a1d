"""The optimal assignment (minimum total cost, rectangular allowed): scipy's solver, imported
only when an assignment is a real choice.

`scipy.optimize.linear_sum_assignment` is the field's exact solver (Crouse's shortest
augmenting path, in C), but importing scipy.optimize costs over a second, most of a short
`kinfuse fuse` (bench_startup's import rows). Most assignments fuse asks for are no choice at
all: people stand apart, so every track's (or group's) nearest body is a different one and its
second nearest is far. Then the row minima, taken alone, are the one optimal assignment (no
other assignment reaches their sum, as each of its rows pays at least its minimum and one pays
more), so they are returned without the solver; only a real choice (two rows wanting the same
column, or a near tie) imports scipy. Measured alternatives (benchmarks/DECISIONS.md): the
`lap` package, scipy.sparse.csgraph and a pure-Python solver are slower or not exact.
"""

from __future__ import annotations

import numpy as np

# A row minimum this far below the row's second smallest cost is a clear choice: far beyond the
# rounding of the float costs (mm, -log densities), so scipy's solver would take the same one.
_CLEAR = 1e-6


def _clear_minima(cost: np.ndarray):
    """(rows, columns) of the row minima of cost (rows <= columns) where each is clearly below
    its row's other costs and no two share a column; None otherwise."""
    n, m = cost.shape
    if m == 1:
        cols = np.zeros(n, np.intp)
        clear = True
    else:
        part = np.partition(cost, 1, axis=1)
        cols = np.argmin(cost, axis=1)
        clear = bool(np.all(part[:, 1] - part[:, 0] > _CLEAR * (1.0 + np.abs(part[:, 0]))))
    if not clear or (n > 1 and len(np.unique(cols)) < n):
        return None
    return np.arange(n, dtype=np.intp), cols.astype(np.intp)


def linear_sum_assignment(cost):
    """(rows, columns): a minimum-total-cost assignment of the 2-D cost matrix (every row of
    the shorter side assigned), as scipy.optimize.linear_sum_assignment returns it: rows in
    ascending order."""
    A = np.asarray(cost, dtype=float)
    if A.ndim == 2 and not A.size:
        return np.zeros(0, np.intp), np.zeros(0, np.intp)
    if A.ndim == 2 and np.isfinite(A).all():
        if A.shape[0] <= A.shape[1]:
            got = _clear_minima(A)
            if got is not None:
                return got
        else:
            got = _clear_minima(A.T)
            if got is not None:
                cols, rows = got
                order = np.argsort(rows)
                return rows[order], cols[order]
    from scipy.optimize import linear_sum_assignment as solve  # a real choice: the solver

    return solve(cost)


def feasible_assignment(cost, feasible):
    """(rows, columns) of the feasible pairs of a minimum-cost assignment of `cost` (2-D, a
    forbidding cost such as 1e9 where `feasible` is False): the most feasible pairs, then the
    cheapest. A row or column with no feasible pair takes part in no such pair, so it is left
    out before solving: a track no body of this sensor can be (it stands elsewhere) is then no
    tie for the solver to break, and the rest is usually no choice at all (see the module doc)."""
    feasible = np.asarray(feasible, bool)
    rows = np.flatnonzero(feasible.any(axis=1))
    cols = np.flatnonzero(feasible.any(axis=0))
    A = np.asarray(cost)[np.ix_(rows, cols)]
    rr, cc = linear_sum_assignment(A)
    keep = feasible[rows[rr], cols[cc]]
    return rows[rr[keep]], cols[cc[keep]]
