"""Strict checks of values read from JSON: numbers are numbers (no strings, no booleans),
integers are integers in a plausible range, arrays have the shape they must have.

Each raises a FormatError naming the file and the place, so that readers stay one line each.
"""

from __future__ import annotations

import numpy as np

from kinfuse.errors import FormatError

# Device clocks start near 0 and run for days; Unix-epoch microseconds are ~1.8e15 now. 10^16 us
# (317 years) is beyond any of them, and sums of a few such times stay far inside int64.
TIMESTAMP_LIMIT_USEC = 10**16
# Joint positions in a sensor's frame: Azure Kinect depth reaches 5.46 m (NFOV 2x2 binned), a
# Kinect v2 8 m; 1 km is beyond any depth camera, and keeps every square and sum the fusion
# takes far from overflow (1e308 joints made numpy overflow in the merge and the filters).
POSITION_LIMIT_MM = 1e6
# In the world frame: the extrinsics' translations are bounded at 1e8 mm (kinfuse.io.extrinsics).
WORLD_POSITION_LIMIT_MM = 1e9
# Orientations are unit quaternions (components within +-1); room for writers that do not
# normalise, none for numbers whose squares overflow.
ORIENTATION_LIMIT = 1e3


def as_int(value, path, where: str, what: str, lo: int = -(2**63), hi: int = 2**63 - 1) -> int:
    """An integer (JSON integer; not a float, string or boolean) within [lo, hi]."""
    if type(value) is not int:
        raise FormatError(path, where, f"{what} must be an integer, got {_kind(value)}")
    if not lo <= value <= hi:
        raise FormatError(path, where, f"{what} {value} is out of range ({lo} to {hi})")
    return value


def as_timestamp(value, path, where: str, what: str = "timestamp_usec") -> int:
    return as_int(value, path, where, what, -TIMESTAMP_LIMIT_USEC, TIMESTAMP_LIMIT_USEC)


def as_dict(value, path, where: str, what: str) -> dict:
    if not isinstance(value, dict):
        raise FormatError(path, where, f"{what} must be an object, got {_kind(value)}")
    return value


def as_list(value, path, where: str, what: str) -> list:
    if not isinstance(value, list):
        raise FormatError(path, where, f"{what} must be an array, got {_kind(value)}")
    return value


def as_array(value, shape: tuple, path, where: str, what: str, dtype=np.float64) -> np.ndarray:
    """A nested JSON array of numbers (null allowed for floats: NaN) of exactly `shape`
    (-1: any length)."""
    try:
        arr = np.array(value, dtype=object)
    except ValueError:
        arr = None
    if arr is None or arr.ndim != len(shape) or any(
            s != -1 and n != s for n, s in zip(arr.shape, shape, strict=True)):
        want = "x".join("N" if s == -1 else str(s) for s in shape)
        raise FormatError(path, where, f"{what} must be {want} numbers")
    flat = arr.ravel().tolist()
    floats = np.dtype(dtype).kind == "f"
    for v in flat:
        t = type(v)
        if not (t is int or (floats and (t is float or v is None))):
            raise FormatError(path, where, f"{what} holds {_kind(v)}, expected numbers")
    try:
        return np.array([np.nan if v is None else v for v in flat], dtype=dtype).reshape(arr.shape)
    except OverflowError:
        raise FormatError(path, where, f"{what} holds a number out of range") from None


def check_limit(arr: np.ndarray, limit: float, path, where: str, what: str,
                unit: str = "") -> None:
    """A FormatError when a finite value of `arr` is beyond +-limit: not a measurement, and its
    squares would overflow downstream. NaN and infinities are left to the reader (a dropped
    joint)."""
    with np.errstate(invalid="ignore"):
        over = np.abs(arr) > limit  # NaN compares False
    if over.any():
        over &= np.isfinite(arr)
    if over.any():
        value = arr[over].flat[0]
        body = f" body {int(np.argwhere(over)[0][0])}" if arr.ndim == 3 and len(arr) > 1 else ""
        raise FormatError(path, f"{where}{body}" if where else body.strip() or None,
                          f"{what} holds {value:g}, beyond +-{limit:g}{unit}: not a plausible "
                          "value")


def _kind(value) -> str:
    if isinstance(value, bool):
        return f"the boolean {str(value).lower()}"
    if isinstance(value, str):
        return f"the string {value[:40]!r}"
    if value is None:
        return "null"
    if isinstance(value, (list, dict)):
        return "an array" if isinstance(value, list) else "an object"
    return f"{type(value).__name__} {value!r}"[:60]
