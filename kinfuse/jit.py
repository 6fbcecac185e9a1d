"""Compiled kernels for the hot loops: one decorator with the house's numba settings.

Per-frame work on a few bodies is dominated by the fixed cost of each numpy call, not by the
arithmetic, so the hottest steps (parsing body lines, merging, matching costs) are small loops
compiled with numba. `cache=True` keeps the machine code on disk (next to the module, or in
numba's per-user cache when the package directory is read-only), so only the first run after an
install pays the compile time. No parallel threads: a fuse runs on one core.
"""

from __future__ import annotations

import numba


def kernel(fn):
    """Compile `fn` (nopython, cached, GIL released)."""
    try:
        return numba.njit(cache=True, nogil=True)(fn)
    except RuntimeError:  # nowhere to write a cache (read-only install, no home): compile per run
        return numba.njit(nogil=True)(fn)
