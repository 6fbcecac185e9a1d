"""Microsoft offline_processor JSON (Azure-Kinect-Samples, body-tracking-samples) as a BodyStream.

The sample writes one JSON object: k4abt_sdk_version, source_file, joint_names (32 k4abt names),
bone_list, and frames[] of {timestamp_usec (device time), frame_id, num_bodies, bodies[] of
{body_id, joint_positions [[x, y, z] mm x 32], joint_orientations [[w, x, y, z] x 32]}}. There are
no confidences: every joint is read as MEDIUM.

The file is one document, often hundreds of MB, and nlohmann::json sorts keys, so joint_names
comes after frames. So it is read in chunks by a small structural scanner (vectorised with
numpy, strings and escapes respected) that hands out one frame object at a time; a first pass
over the structure reads the small members and counts the frames before any frame is parsed.
Memory is one chunk plus one frame, whatever the length of the capture.

Why not a streaming JSON library: measured (2 bodies per frame, 3000 frames, one core), ijson's
C backend yields frames (`items(f, "frames.item")`) at about the rate of this reader (5400-5800
vs 5700-6100 frames/s), but the members after frames (joint_names, checked before any frame is
used) need a second pass of its event parser over the whole file, and that alone costs 1.7x
this reader's whole read: ijson would take ~2.7x as long. The vectorised scan here finds them
without parsing numbers.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import orjson

from kinfuse.errors import FormatError
from kinfuse.io.base import BodyStream, StreamInfo, frame_from_bodies
from kinfuse.skeleton import K4ABT32, BodyFrame

CHUNK_BYTES = 1 << 20
_SUPPORTED_MAJOR = "1"  # k4abt 1.x: the 32-joint model
# Older samples spell joint 1 SPINE_NAVAL (the SDK enum's old spelling).
_ALIASES = {"SPINE_NAVAL": "SPINE_NAVEL"}

_STRUCTURAL = np.zeros(256, bool)
_STRUCTURAL[list(b"{}[],:")] = True
_DELTA = np.zeros(256, np.int64)
_DELTA[list(b"{[")] = 1
_DELTA[list(b"}]")] = -1
_OPEN, _CLOSE, _COMMA, _COLON = ord("{"), ord("}"), ord(","), ord(":")
_LBRACKET, _RBRACKET = ord("["), ord("]")
_MATCH = {_CLOSE: _OPEN, _RBRACKET: _LBRACKET}
_SPACE = re.compile(rb"\s*")


def _structure(chunk: bytes, in_string: int, carry_backslashes: int, depth: int):
    """The structural characters of one chunk that lie outside strings, vectorised.

    Returns (offsets in the chunk, characters, depth after each, offset of the first closer
    that takes the depth below zero or None, (in_string, carry_backslashes, depth) for the
    next chunk). A quote is escaped by an odd run of backslashes before it, which may start in
    the previous chunk.
    """
    a = np.frombuffer(chunk, np.uint8)
    q = np.flatnonzero(a == 34)
    if q.size:
        prev = np.zeros(q.size, bool)
        inner = q > 0
        prev[inner] = a[q[inner] - 1] == 92
        prev[0] |= bool(q[0] == 0 and carry_backslashes)
        if prev.any():  # rare: only strings with escaped characters
            keep = np.ones(q.size, bool)
            for k in np.flatnonzero(prev).tolist():
                p = int(q[k])
                run = 0
                while p - run - 1 >= 0 and a[p - run - 1] == 92:
                    run += 1
                if p - run == 0:
                    run += carry_backslashes
                keep[k] = run % 2 == 0
            q = q[keep]
    cand = np.flatnonzero(_STRUCTURAL[a])
    cand = cand[((np.searchsorted(q, cand) + in_string) & 1) == 0]
    chars = a[cand]
    delta = _DELTA[chars]
    after = np.cumsum(delta) + depth
    unbalanced = None
    if after.size and after.min() < 0:
        # Stop there: the events before it are checked first (a mismatched bracket says more).
        bad = int(np.argmax(after < 0))
        unbalanced = int(cand[bad])
        cand, chars, after = cand[:bad], chars[:bad], after[:bad]
    run = 0  # trailing backslashes may escape a quote at the next chunk's start
    while run < a.size and a[a.size - 1 - run] == 92:
        run += 1
    carry = run + (carry_backslashes if run == a.size else 0)
    new_depth = int(after[-1]) if after.size else depth
    return cand, chars, after, unbalanced, ((in_string + q.size) & 1, carry, new_depth)


class _Scanner:
    """Walk the top-level object of a JSON file in chunks.

    `events(frames=True)` yields ("member", key, value) for every top-level member except
    frames, ("frame", byte_offset, bytes) for every element of the frames array (only the
    count when frames=False), and finally ("end", truncated_at_byte_or_None, n_frames).
    Structural characters outside strings are found per chunk with numpy; Python only looks at
    the few that sit at depth <= 2 (a frame's own braces, the commas between frames, members).
    """

    def __init__(self, path: str):
        self.path = path

    def _error(self, offset: int, expected: str):
        return FormatError(self.path, f"byte {offset}", expected)

    def events(self, frames: bool = True):
        path = self.path
        depth = 0
        in_string = 0
        carry_backslashes = 0
        base = 0  # file offset of the current chunk
        buf = b""  # the bytes from buf_base to the end of the current chunk
        buf_base = 0
        keep_from = 0  # the first byte still needed when the next chunk arrives
        state = "start"  # start | members | done
        member_start = colon = key = None
        frames_state = None  # None | expect_array | in_array | closed
        frame_start = gap_start = None  # gap: from the last frame's end to the next "{"
        n_frames = 0
        stack: list[int] = []  # bracket kinds opened at depth <= 2

        def piece(start, end):
            return memoryview(buf)[start - buf_base:end - buf_base]

        try:
            f = open(path, "rb")
        except FileNotFoundError:
            raise FormatError(path, None, "file not found") from None
        with f:
            while True:
                chunk = f.read(CHUNK_BYTES)
                if not chunk:
                    break
                chunk_end = base + len(chunk)
                if state == "done":
                    if chunk.strip():
                        first = base + _SPACE.match(chunk).end()
                        raise self._error(first, "unexpected data after the JSON object")
                    base = chunk_end
                    continue
                if state == "start":
                    first = _SPACE.match(chunk).end()
                    if first < len(chunk) and chunk[first] != _OPEN:
                        raise self._error(base + first,
                                          "expected a JSON object (offline_processor output)")
                drop = min(max(0, keep_from - buf_base), len(buf))
                buf = buf[drop:] + chunk
                buf_base += drop
                cand, chars, after, unbalanced, (in_string, carry_backslashes, depth) = \
                    _structure(chunk, in_string, carry_backslashes, depth)
                if unbalanced is not None:
                    unbalanced += base
                sel = np.flatnonzero(np.minimum(after - _DELTA[chars], after) <= 2)
                for p, c, d in zip((cand[sel] + base).tolist(), chars[sel].tolist(),
                                   after[sel].tolist(), strict=True):
                    if c == _OPEN or c == _LBRACKET:
                        if d <= 3:
                            stack.append(c)
                    elif c == _CLOSE or c == _RBRACKET:
                        if stack.pop() != _MATCH[c]:
                            raise self._error(p, f"mismatched {chr(c)!r}")
                    if state == "start":  # the first event is the object's "{" (checked above)
                        state, member_start = "members", p + 1
                        continue
                    if frames_state == "expect_array":
                        if c != _LBRACKET or d != 2:
                            raise self._error(p, "frames must be an array of frame objects")
                        frames_state, gap_start = "in_array", p + 1
                        continue
                    if frames_state == "in_array":
                        if c == _OPEN and d == 3:
                            gap = piece(gap_start, p).tobytes().strip()
                            if gap != (b"," if n_frames else b""):
                                raise self._error(gap_start, "frames[] elements must be objects")
                            frame_start = p
                        elif c == _CLOSE and d == 2:
                            if frames:
                                yield "frame", frame_start, piece(frame_start, p + 1)
                            n_frames += 1
                            frame_start, gap_start = None, p + 1
                        elif c == _RBRACKET and d == 1:
                            if piece(gap_start, p).tobytes().strip():
                                raise self._error(gap_start, "frames[] elements must be objects")
                            frames_state = "closed"
                        continue
                    if c == _COLON and d == 1:
                        try:
                            key = orjson.loads(piece(member_start, p))
                        except orjson.JSONDecodeError:
                            key = None
                        if not isinstance(key, str):
                            raise self._error(member_start, "expected a member name")
                        colon = p
                        if key == "frames":
                            frames_state = "expect_array"
                    elif (c == _COMMA and d == 1) or (c == _CLOSE and d == 0):
                        if colon is None:
                            if c == _COMMA or piece(member_start, p).tobytes().strip():
                                raise self._error(member_start, 'expected "name": value')
                        elif key != "frames":
                            try:
                                value = orjson.loads(piece(colon + 1, p))
                            except orjson.JSONDecodeError as e:
                                raise self._error(colon + 1 + e.pos,
                                                  f"{key}: not valid JSON ({e.msg})") from None
                            yield "member", key, value
                        elif frames_state != "closed":
                            raise self._error(colon + 1, "frames must be an array")
                        frames_state = None
                        member_start, colon, key = p + 1, None, None
                        if c == _CLOSE:
                            state = "done"
                            rest = chunk[p + 1 - base:]
                            if rest.strip():
                                first = p + 1 + _SPACE.match(rest).end()
                                raise self._error(first, "unexpected data after the JSON object")
                            break
                if unbalanced is not None and state != "done":
                    raise self._error(unbalanced, "unbalanced closing bracket")
                if frames_state == "in_array":
                    keep_from = frame_start if frame_start is not None else gap_start
                elif frames_state is None and state == "members":
                    keep_from = member_start
                else:
                    keep_from = chunk_end
                base = chunk_end
        if base == 0:
            raise FormatError(path, "byte 0", "empty file, expected offline_processor JSON")
        if state == "start":
            raise self._error(0, "expected a JSON object (offline_processor output)")
        yield "end", (None if state == "done" else base), n_frames


def _check_joint_names(path: str, names) -> None:
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise FormatError(path, "joint_names", "expected a list of joint names")
    got = [_ALIASES.get(n.upper(), n.upper()) for n in names]
    if len(got) != K4ABT32.n_joints:
        raise FormatError(path, "joint_names", f"unknown joint set: {len(got)} joints, expected "
                          f"the {K4ABT32.n_joints} k4abt joints")
    for i, (g, want) in enumerate(zip(got, K4ABT32.joint_names, strict=True)):
        if g != want:
            raise FormatError(path, "joint_names", f"unknown joint set: joint {i} is {names[i]!r}, "
                              f"expected {want!r} (k4abt32 order)")


def _stem(path: str) -> str:
    return Path(path).name.split(".", 1)[0]


class K4abtJsonReader(BodyStream):
    """Stream the frames of an offline_processor JSON file; a context manager.

    The sensor id is the file stem unless `sensor` is given. A file cut short (a capture
    interrupted while the JSON was written) yields the complete frames before the cut, with a
    warning; members after the frames (joint_names, version) are then assumed.
    """

    def __init__(self, path, sensor: str | None = None):
        super().__init__()
        self.path = str(path)
        self._scanner = _Scanner(self.path)
        header: dict = {}
        truncated_at = None
        n_frames = 0
        for kind, a, b in self._scanner.events(frames=False):
            if kind == "member":
                header[a] = b
            else:
                truncated_at, n_frames = a, b
        self.header = header
        self._validate(header, truncated_at)
        self.truncated_at = truncated_at
        self.info = StreamInfo(
            path=self.path,
            format="k4abt_json",
            sensor=sensor or _stem(self.path),
            joint_set=K4ABT32,
            extra={"k4abt_sdk_version": header.get("k4abt_sdk_version"),
                   "source_file": header.get("source_file"), "n_frames": n_frames},
        )

    def _validate(self, header: dict, truncated_at):
        path = self.path
        version = header.get("k4abt_sdk_version")
        if version is None:
            if truncated_at is None:
                raise FormatError(path, "k4abt_sdk_version", "missing; not offline_processor JSON?")
            self.warnings.append(f"{path}: k4abt_sdk_version missing (file truncated)")
        elif not isinstance(version, str) or version.split(".")[0] != _SUPPORTED_MAJOR:
            raise FormatError(path, "k4abt_sdk_version", f"unsupported version {version!r} "
                              f"(kinfuse reads k4abt {_SUPPORTED_MAJOR}.x, 32 joints)")
        if "joint_names" in header:
            _check_joint_names(path, header["joint_names"])
        elif truncated_at is None:
            raise FormatError(path, "joint_names", "missing; expected the 32 k4abt joint names")
        else:
            self.warnings.append(f"{path}: joint_names missing (file truncated), assuming k4abt32")

    def __iter__(self) -> Iterator[BodyFrame]:
        path = self.path
        for kind, a, b in self._scanner.events(frames=True):
            if kind == "member":
                continue
            if kind == "end":
                if a is not None:
                    self.warnings.append(
                        f"{path}:byte {a}: file ends inside the JSON (cut write); read "
                        f"{self.frames_read} complete frames, the incomplete last one is lost")
                break
            offset, raw = a, b
            where = f"byte {offset}"
            try:
                rec = orjson.loads(raw)
            except orjson.JSONDecodeError as e:
                raise FormatError(path, f"byte {offset + e.pos}",
                                  f"frame {self.frames_read}: not valid JSON ({e.msg})") from None
            try:
                ts, bodies = rec["timestamp_usec"], rec["bodies"]
                fid = rec.get("frame_id", self.frames_read)
            except (KeyError, TypeError):
                raise FormatError(path, where, "a frame needs timestamp_usec and bodies") from None
            if not isinstance(ts, int) or not isinstance(fid, int) or not isinstance(bodies, list):
                raise FormatError(path, where, "timestamp_usec and frame_id must be integers and "
                                  "bodies a list")
            if rec.get("num_bodies", len(bodies)) != len(bodies):
                raise FormatError(path, where, f"num_bodies is {rec['num_bodies']} but "
                                  f"{len(bodies)} bodies follow")
            self.frames_read += 1
            yield frame_from_bodies(self, bodies, ts, fid, where)
        self.finish_warnings()
