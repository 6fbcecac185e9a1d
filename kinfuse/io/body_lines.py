"""The fast path for body-stream frame lines in any writer's layout: simdjson, numbers straight
into arrays.

Most of the time of reading a body stream went into building a Python float per number (orjson,
msgspec: both ~1500 objects per 6-body line) and walking them into arrays. pysimdjson parses the
line into its own tape and `Array.as_buffer` copies a (nested) array's numbers into a buffer in
C, so a frame costs one parse and three buffer copies per body whatever the layout: whitespace,
key order, 17-digit floats and missing optional fields all take this path (benchmarks/bench_io.py
measures it against orjson and msgspec on each of them; RESULTS.md has the decision).

This path never raises: anything it does not take returns None and the reader runs the general
path (orjson and kinfuse.io.base.frame_from_bodies), so results and error messages for odd or
malformed lines are that path's. Not taken: non-numbers among the joints (null, booleans),
numbers simdjson cannot hold (1e400, integers past 64 bits), ids or timestamps that are not
integers, confidences outside 0..3, positions or orientations beyond kinfuse.io.values'
plausible bounds, joint arrays of another shape, lines with arrays beyond the
schema's, and objects with a duplicate key (the general path keeps the last, simdjson finds the
first). Shapes: `as_buffer` flattens any nesting, so each field must have J entries and J x 3,
J x 4 or J values, and the line's structure (its brackets and commas in order, numbers and
whitespace dropped) exactly the schema's count of '[' and exactly one array of 3 values per
joint position and one of 4 per joint orientation. With the per-field totals that pins every
joint: a joint with too many values next to one with too few (`[x,y,z,w],[x,y]`) leaves one
3-array too few, which no other field can make up without leaving a 4-array too few. Asking simdjson for each
joint's length would cost about as much again as the parse; the structure costs one
bytes.translate pass and byte counts on a string a fifth of the line's length (its cost:
benchmarks/RESULTS.md).
"""

from __future__ import annotations

import numpy as np

from kinfuse.io.values import ORIENTATION_LIMIT, POSITION_LIMIT_MM
from kinfuse.skeleton import BodyFrame, Confidence

_IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])
_MEDIUM, _HIGH = int(Confidence.MEDIUM), int(Confidence.HIGH)
_MIN_INT64, _MAX_INT64 = -2**63, 2**63 - 1
# every byte but the ones that give an array its shape ("[", "]", ",")
_NOT_STRUCTURE = bytes(c for c in range(256) if c not in b"[],")
_MAX_USEC = 10**16  # kinfuse.io.values.TIMESTAMP_LIMIT_USEC: beyond it, the general path says so
_POSITION_LIMIT, _ORIENTATION_LIMIT = POSITION_LIMIT_MM, ORIENTATION_LIMIT  # (kinfuse.io.values)
# What simdjson raises for a line or a value it does not take (RuntimeError: a parser still
# referenced by a live proxy, which the finally below prevents; kept as a safety net).
_NOT_TAKEN = (ValueError, TypeError, KeyError, IndexError, AttributeError, RuntimeError,
              OverflowError)


class BodyLineParser:
    """Parse frame lines of one joint count: `parse(line, default_frame_id)` is a BodyFrame, or
    None for the general path."""

    def __init__(self, n_joints: int):
        import simdjson  # ~0.05 s; only body-stream readers need it

        self.n_joints = n_joints
        self._object = simdjson.Object
        self._parser = simdjson.Parser()

    def parse(self, line: bytes, default_frame_id: int = 0) -> BodyFrame | None:
        try:
            doc = self._parser.parse(line)
        except _NOT_TAKEN:
            return None
        try:
            return self._frame(doc, line, default_frame_id)
        except _NOT_TAKEN:
            return None
        finally:
            del doc  # the parser refuses the next line while a proxy into this one lives

    def _frame(self, doc, line: bytes, default_frame_id: int) -> BodyFrame | None:
        if not isinstance(doc, self._object) or len(set(doc.keys())) != len(doc):
            return None
        ts = doc["timestamp_usec"]
        fid = doc.get("frame_id", default_frame_id)
        bodies = doc["bodies"]
        if type(ts) is not int or type(fid) is not int or not (
                -_MAX_USEC <= ts <= _MAX_USEC and _MIN_INT64 <= fid <= _MAX_INT64):
            return None
        J = self.n_joints
        n = len(bodies)
        if n == 0:
            return BodyFrame.empty(J, ts, fid) if line.count(b"[") == 1 else None
        first = bodies[0]
        has_quat = "joint_orientations" in first
        has_conf = "joint_confidences" in first
        del first
        if not _shaped(line, n, J, has_quat, has_conf):
            return None
        ids = []
        pos, quat, conf = bytearray(), bytearray(), bytearray()
        for b in bodies:
            body_id = b["body_id"]
            if type(body_id) is not int or len(set(b.keys())) != len(b):
                return None
            ids.append(body_id)
            p = b["joint_positions"]
            if len(p) != J:
                return None
            pos += p.as_buffer(of_type="d")
            if has_quat:
                q = b["joint_orientations"]
                if len(q) != J:
                    return None
                quat += q.as_buffer(of_type="d")
            if has_conf:  # a flat array: its length is its bytes (J entries, 8 each)
                conf += b["joint_confidences"].as_buffer(of_type="u")
                if len(conf) != len(ids) * J * 8:
                    return None
            del b
        if len(pos) != n * J * 24 or len(quat) != (n * J * 32 if has_quat else 0) \
                or len(conf) != (n * J * 8 if has_conf else 0):
            return None
        flat = np.frombuffer(pos, np.float64)  # writable: a bytearray's
        if not _within(flat, _POSITION_LIMIT):
            return None
        positions = flat.reshape(n, J, 3)
        if has_quat:
            flat = np.frombuffer(quat, np.float64)
            if not _within(flat, _ORIENTATION_LIMIT):
                return None
            orientations = flat.reshape(n, J, 4)
        else:
            orientations = np.broadcast_to(_IDENTITY, (n, J, 4)).copy()
        if has_conf:
            levels = np.frombuffer(conf, np.uint64).reshape(n, J)
            if levels.max() > _HIGH:
                return None
            confidence = levels.astype(np.uint8)
        else:
            confidence = np.full((n, J), _MEDIUM, np.uint8)
        return BodyFrame(ts, fid, np.array(ids, np.int64), positions, orientations, confidence)


def _within(flat: np.ndarray, limit: float) -> bool:
    """Every value within +-limit (the general path says which is not). Two reductions: a sum
    of squares would be one, but overflows (a warning) on the very values it is to refuse."""
    return bool(-limit <= flat.min() and flat.max() <= limit)


def _shaped(line: bytes, n: int, J: int, has_quat: bool, has_conf: bool) -> bool:
    """Whether the line's arrays have the schema's structure (see the module docstring): as many
    '[' as the schema's arrays, one of 3 values per joint position, one of 4 per joint
    orientation (a confidence array of J values counts where J is
    3 or 4). Brackets or commas inside strings can only make it refuse: the general path runs."""
    s = line.translate(None, _NOT_STRUCTURE)  # one C pass; numpy's compress measured slower
    per_body = 1 + J + (1 + J if has_quat else 0) + (1 if has_conf else 0)
    conf = n if has_conf else 0
    # No test for arrays of 0-2 values is needed: with J arrays per field and the fields'
    # totals, exactly n*J arrays of 3 and n*J of 4 leave no room for one of another length.
    return (s.count(b"[") == 1 + n * per_body
            and s.count(b"[,,]") == n * J + (conf if J == 3 else 0)
            and s.count(b"[,,,]") == (n * J if has_quat else 0) + (conf if J == 4 else 0))
