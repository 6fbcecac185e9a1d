"""A strict fast path for body-stream lines in the exact layout BodiesJsonlWriter writes.

Most of the time of reading a body stream went into building nested Python lists and dicts
(orjson) and walking them into arrays. A line in the writer's own layout is read instead as:

1. its skeleton (the line with every number character `-.0-9` deleted) must equal the
   expected skeleton for its number of bodies, byte for byte: same keys in the same order,
   same brackets, J joints of 3 and 4 values, J confidences, no spaces, no exponents, no null;
2. blanking the keys and brackets leaves the numbers separated by commas: one orjson.loads of
   that flat list checks every number's JSON syntax and yields them in order;
3. one struct.pack_into a float64 array (the cheapest conversion of a list of Python numbers),
   then the bodies are a reshaped (N, 1 + 8J) matrix.

Anything else (other layouts, exponents, null joints, wrong types or ranges) returns None and
the reader takes its general path, so results and error messages are those of that path.
"""

from __future__ import annotations

from struct import Struct

import numpy as np
import orjson

from kinfuse.skeleton import BodyFrame

_NUMBER_CHARS = b"-.0123456789"
# With the skeleton checked, every other character of the line is a key or a bracket: they
# become spaces (not deleted, so that a digit slipped into a key cannot join a number).
_STRUCTURE_CHARS = b'"_:[]{}abcdefghijklmnopqrstuvwxyz'
_BLANK_STRUCTURE = bytes.maketrans(_STRUCTURE_CHARS, b" " * len(_STRUCTURE_CHARS))


class BodyLineParser:
    """Parse lines of one joint count; `parse(line)` is a BodyFrame or None (not this layout)."""

    def __init__(self, n_joints: int):
        J = self.n_joints = n_joints
        self.width = 1 + 8 * J  # per body: id, 3J positions, 4J orientations, J confidences
        self._head = b'{"timestamp_usec":,"frame_id":,"bodies":['
        self._body = (b'{"body_id":,"joint_positions":[' + b"[,,],".join([b""] * J) + b'[,,]],'
                      b'"joint_orientations":[' + b"[,,,],".join([b""] * J) + b'[,,,]],'
                      b'"joint_confidences":[' + b"," * (J - 1) + b"]}")
        self._tail = b"]}\n"
        # skeleton length -> (skeleton, number of bodies, packer of all the line's numbers)
        self._skeletons: dict[int, tuple[bytes, int, Struct]] = {}

    def _skeleton(self, length: int) -> tuple[bytes, int, Struct] | None:
        """The skeleton of a line of this length, if one exists (each body count has its own
        length), its number of bodies and a packer of its numbers as float64."""
        known = self._skeletons.get(length)
        if known is None:
            extra = length - len(self._head) - len(self._tail)  # n bodies and n - 1 commas
            n, rest = divmod(extra + 1, len(self._body) + 1) if extra else (0, 0)
            if n < 0 or rest or len(self._skeletons) >= 256:  # a bound against odd input
                return None
            skeleton = self._head + b",".join([self._body] * n) + self._tail
            known = self._skeletons[length] = (skeleton, n, Struct(f"{2 + n * self.width}d"))
        return known

    def parse(self, line: bytes) -> BodyFrame | None:
        """The frame of one line (newline included), or None: not this layout, for the
        general path. Positions and orientations are views of one float64 buffer."""
        skeleton = line.translate(None, _NUMBER_CHARS)
        known = self._skeleton(len(skeleton))
        if known is None or known[0] != skeleton:
            return None
        n = known[1]
        numbers = line.translate(_BLANK_STRUCTURE)
        if not n:
            numbers += b"0"  # `"bodies":[]}` leaves a comma after the frame id
        try:
            values = orjson.loads(b"[" + numbers + b"]")
        except orjson.JSONDecodeError:
            return None  # a slot that is not a JSON number
        ts, fid = values[0], values[1]
        if type(ts) is not int or type(fid) is not int:
            return None
        J = self.n_joints
        if not n:
            return BodyFrame.empty(J, ts, fid)
        try:  # ids as the general path converts them (from the parsed numbers, exactly)
            ids = np.array(values[2::self.width], np.int64)
        except OverflowError:
            return None
        flat = np.empty(len(values))  # writable, unlike an array over packed bytes
        known[2].pack_into(flat, 0, *values)
        bodies = flat[2:].reshape(n, self.width)
        conf = bodies[:, 1 + 7 * J:]
        levels = conf.astype(np.uint8)
        # levels 0..3 written as integers; anything else is the general path's to judge
        if not ((levels == conf).all() and levels.max() <= 3):
            return None
        return BodyFrame(ts, fid, ids, bodies[:, 1:1 + 3 * J].reshape(n, J, 3),
                         bodies[:, 1 + 3 * J:1 + 7 * J].reshape(n, J, 4), levels)
