"""The optimal assignment (minimum total cost, rectangular allowed): scipy's own solver,
loaded without importing scipy.optimize.

`scipy.optimize.linear_sum_assignment` is the field's exact solver (Crouse's shortest
augmenting path, in C), but importing scipy.optimize costs 1.0-1.4 s, most of a short
`kinfuse fuse`. The solver itself is the self-contained extension scipy/optimize/_lsap (numpy
C API only), which loads in about a millisecond on its own. Measured alternatives
(benchmarks/RESULTS.md): scipy.sparse.csgraph's min_weight_full_bipartite_matching costs 0.5 s
to import and needs a full matching; the `lap` package (lapjv) costs 50-100 us per call on
the <= 12 x 12 matrices fuse solves (scipy: 4-10 us), and its extend_cost path gave a
non-optimal total on 4 of 20000 random matrices with 1e9 "forbidden" entries. A pure-Python
solver would cost more per call than the whole C call, many times per frame.

If the extension cannot be loaded this way (another scipy layout), the public import is used:
slower to start, same results.
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
from pathlib import Path


def _load_lsap():
    try:
        spec = importlib.util.find_spec("scipy")
        if spec is None or not spec.submodule_search_locations:
            raise ImportError("scipy not found")
        folder = Path(next(iter(spec.submodule_search_locations))) / "optimize"
        for suffix in importlib.machinery.EXTENSION_SUFFIXES:
            path = folder / f"_lsap{suffix}"
            if path.exists():
                loader = importlib.machinery.ExtensionFileLoader("scipy.optimize._lsap",
                                                                 str(path))
                module_spec = importlib.util.spec_from_file_location(
                    "scipy.optimize._lsap", path, loader=loader)
                module = importlib.util.module_from_spec(module_spec)
                loader.exec_module(module)
                return module.linear_sum_assignment
    except (ImportError, OSError, AttributeError):
        pass
    from scipy.optimize import linear_sum_assignment as public

    return public


_solve = _load_lsap()


def linear_sum_assignment(cost):
    """(rows, columns): a minimum-total-cost assignment of the 2-D cost matrix (every row of
    the shorter side assigned), as scipy.optimize.linear_sum_assignment returns it."""
    return _solve(cost)
