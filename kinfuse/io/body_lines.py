"""A strict fast path for body-stream lines in the exact layout BodiesJsonlWriter writes.

Most of the time of reading a body stream went into building nested Python lists and dicts
(orjson) and walking them into arrays. A line in the writer's own layout is instead walked once
by a compiled kernel (kinfuse.io.json_numbers.parse_body_line) that checks it against that
layout: the same keys in the same order, the same brackets and commas byte for byte, J joints
of 3 and 4 values and J confidences per body, no spaces, the newline at the end. Each number is
parsed with the strict JSON number grammar straight into the frame's arrays; floats only when
they can be rounded exactly as orjson rounds them (a decimal mantissa of at most 18 digits and
at most 2^53, decimal exponent within +-22, which covers everything the writer writes, exponents
like 1e-06 included).

Anything else (other layouts, null joints, longer mantissas, large exponents, ids or timestamps
that are not integers of at most 18 digits, confidences other than the integers 0..3) returns
None and the reader takes its general path, so results and error messages are those of that
path.
"""

from __future__ import annotations

import numpy as np

from kinfuse.io.json_numbers import OK, parse_body_line
from kinfuse.skeleton import BodyFrame


class BodyLineParser:
    """Parse lines of one joint count; `parse(line)` is a BodyFrame or None (not this layout)."""

    def __init__(self, n_joints: int):
        self.n_joints = n_joints

    def parse(self, line: bytes) -> BodyFrame | None:
        """The frame of one line (newline included), or None: not this layout, for the
        general path. The arrays are the kernel's own (writable, C-contiguous)."""
        code, ts, fid, ids, pos, quat, conf = parse_body_line(
            np.frombuffer(line, np.uint8), self.n_joints)
        if code != OK:
            return None
        return BodyFrame(ts, fid, ids, pos, quat, conf)
