"""kinfuse.jit: kernels compile, and still do where numba has nowhere to keep its cache."""

from __future__ import annotations

import numba
import numpy as np

from kinfuse import jit


def _sum_squares(x):
    s = 0.0
    for v in x:
        s += v * v
    return s


def test_kernel_compiles_a_loop():
    f = jit.kernel(_sum_squares)
    assert f(np.arange(4.0)) == 14.0


def test_kernel_without_a_cache_location_still_compiles(monkeypatch):
    real = numba.njit

    def njit(**options):
        if options.get("cache"):  # what numba raises when no cache locator is usable
            raise RuntimeError("cannot cache function: no locator available")
        return real(**options)

    monkeypatch.setattr(jit.numba, "njit", njit)
    f = jit.kernel(_sum_squares)
    assert f(np.arange(3.0)) == 5.0
