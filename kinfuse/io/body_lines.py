"""A strict fast path for body-stream lines in the exact layout BodiesJsonlWriter writes.

Most of the time of reading a body stream went into building nested Python lists and dicts
(orjson) and walking them into arrays. A line in the writer's own layout is instead walked once
by a compiled kernel (kinfuse.io.json_numbers.parse_body_line) against the expected template:
the same keys in the same order, the same brackets and commas byte for byte, J joints of 3 and
4 values and J confidences per body, no spaces, the newline at the end. Each number slot is
parsed with the strict JSON number grammar straight into the frame's arrays; floats only when
they can be rounded exactly as orjson rounds them (at most 2^53 as a decimal mantissa, decimal
exponent within +-22, which covers everything the writer writes, exponents like 1e-06 included).

Anything else (other layouts, null joints, longer mantissas, large exponents, ids or timestamps
that are not int64 integers, confidences other than the integers 0..3) returns None and the
reader takes its general path, so results and error messages are those of that path.
"""

from __future__ import annotations

import numpy as np

from kinfuse.io.json_numbers import (
    OK,
    SLOT_CONFIDENCE,
    SLOT_HEAD_INT,
    SLOT_ID,
    SLOT_ORIENTATION,
    SLOT_POSITION,
    parse_body_line,
)
from kinfuse.skeleton import BodyFrame


def _template(text: str, **slots: int) -> np.ndarray:
    """Template bytes from text with {name} number slots."""
    return np.frombuffer(text.format(**{k: chr(v) for k, v in slots.items()}).encode(), np.uint8)


class BodyLineParser:
    """Parse lines of one joint count; `parse(line)` is a BodyFrame or None (not this layout)."""

    def __init__(self, n_joints: int):
        J = self.n_joints = n_joints
        joints = ",".join(["[" + ",".join(["{p}"] * 3) + "]"] * J)
        quats = ",".join(["[" + ",".join(["{q}"] * 4) + "]"] * J)
        self._head = _template('{{"timestamp_usec":{h},"frame_id":{h},"bodies":[', h=SLOT_HEAD_INT)
        self._body = _template(
            '{{"body_id":{i},"joint_positions":[' + joints + '],"joint_orientations":[' + quats
            + '],"joint_confidences":[' + ",".join(["{c}"] * J) + "]}}",
            i=SLOT_ID, p=SLOT_POSITION, q=SLOT_ORIENTATION, c=SLOT_CONFIDENCE)
        self._tail = _template("]}}\n")

    def parse(self, line: bytes) -> BodyFrame | None:
        """The frame of one line (newline included), or None: not this layout, for the
        general path. The arrays are the kernel's own (writable, C-contiguous)."""
        code, ts, fid, ids, pos, quat, conf = parse_body_line(
            np.frombuffer(line, np.uint8), self._head, self._body, self._tail, self.n_joints)
        if code != OK:
            return None
        return BodyFrame(ts, fid, ids, pos, quat, conf)
