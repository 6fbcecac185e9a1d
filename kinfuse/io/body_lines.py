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
integers, confidences outside 0..3, joint arrays of another shape, lines with arrays beyond the
schema's, and objects with a duplicate key (the general path keeps the last, simdjson finds the
first). Shapes: `as_buffer` flattens any nesting, so each field must have J entries and J x 3,
J x 4 or J values, and the line exactly the schema's count of '[' (one numpy pass, ~4 us of a
6-body line's ~55): no number can then sit in an array of its own, and, as on the general
path, only a joint with too many values next to one with too few in the same body would slip
through (checking each joint's length would cost as much again as the parse).
"""

from __future__ import annotations

import numpy as np

from kinfuse.skeleton import BodyFrame, Confidence

_IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])
_MEDIUM, _HIGH = int(Confidence.MEDIUM), int(Confidence.HIGH)
_MIN_INT64, _MAX_INT64 = -2**63, 2**63 - 1
_LBRACKET = ord("[")
_MAX_USEC = 10**16  # kinfuse.io.values.TIMESTAMP_LIMIT_USEC: beyond it, the general path says so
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
        per_body = 1 + J + (1 + J if has_quat else 0) + (1 if has_conf else 0)
        if np.count_nonzero(np.frombuffer(line, np.uint8) == _LBRACKET) != 1 + n * per_body:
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
            if has_conf:
                conf += b["joint_confidences"].as_buffer(of_type="u")
            del b
        if len(pos) != n * J * 24 or len(quat) != (n * J * 32 if has_quat else 0) \
                or len(conf) != (n * J * 8 if has_conf else 0):
            return None
        positions = np.frombuffer(pos, np.float64).reshape(n, J, 3)  # writable: a bytearray's
        if has_quat:
            orientations = np.frombuffer(quat, np.float64).reshape(n, J, 4)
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
