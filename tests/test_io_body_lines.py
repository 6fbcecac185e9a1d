"""The simdjson fast path for body-stream lines: it takes any layout of the schema, must read
exactly what the general path reads, and leave every line it does not take (or that is
malformed) to the general path."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import orjson
import pytest

from kinfuse.errors import FormatError
from kinfuse.io.bodies_jsonl import BodiesJsonlReader, BodiesJsonlWriter, frame_from_record
from kinfuse.io.body_lines import BodyLineParser
from kinfuse.io.values import ORIENTATION_LIMIT, POSITION_LIMIT_MM
from kinfuse.skeleton import K4ABT32, KINECT_V2_25, BodyFrame


def _random_frame(rng, i: int, J: int = 32) -> BodyFrame:
    n = int(rng.integers(0, 8))
    scale = rng.choice([1e-7, 1e-3, 1.0, 400.0, 1e5])  # tiny values print with exponents
    pos = rng.normal(0, scale, (n, J, 3)) + rng.choice([0.0, 2500.0])
    pos[rng.random((n, J, 3)) < 0.02] = -0.0
    pos[rng.random((n, J, 3)) < 0.02] = 7.0  # integral floats
    q = rng.normal(size=(n, J, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q[rng.random((n, J, 4)) < 0.05] = 0.0
    ids = rng.choice(2**40, n, replace=False) - 2**39 if rng.random() < 0.2 else np.arange(n) + i
    conf = rng.integers(0, 4, (n, J)).astype(np.uint8)
    return BodyFrame(int(rng.integers(-10**6, 10**15)), i, ids.astype(np.int64), pos, q, conf)


def _read(path, fast: bool, monkeypatch):
    """Every frame of a stream (or the FormatError it raises), by the fast or general path."""
    with monkeypatch.context() as m:
        if not fast:
            m.setattr(BodyLineParser, "parse", lambda self, *a: None)
        try:
            with BodiesJsonlReader(path) as r:
                frames = list(r)
            return frames, r.warnings, r.dropped_joints
        except FormatError as e:
            return str(e)


def _same(a, b):
    if isinstance(a, str) or isinstance(b, str):
        assert a == b
        return
    (fa, wa, da), (fb, wb, db) = a, b
    assert (wa, da) == (wb, db)
    assert len(fa) == len(fb)
    for x, y in zip(fa, fb, strict=True):
        assert (x.timestamp_usec, x.frame_id) == (y.timestamp_usec, y.frame_id)
        for u, v in ((x.ids, y.ids), (x.positions_mm, y.positions_mm), (x.quat_wxyz, y.quat_wxyz),
                     (x.confidence, y.confidence)):
            assert u.dtype == v.dtype and u.shape == v.shape
            np.testing.assert_array_equal(u, v)
            if u.dtype.kind == "f":  # -0.0 stays -0.0
                np.testing.assert_array_equal(np.signbit(u), np.signbit(v))


@pytest.mark.parametrize("js", [K4ABT32, KINECT_V2_25])
def test_fast_path_reads_what_the_general_path_reads(tmp_path, monkeypatch, js):
    rng = np.random.default_rng(3)
    frames = [_random_frame(rng, i, js.n_joints) for i in range(300)]
    frames[5].positions_mm[...] = np.nan if frames[5].n_bodies else 0.0  # null joints
    path = tmp_path / "s.bodies.jsonl"
    with BodiesJsonlWriter(path, "s", js) as w:
        for f in frames:
            w.write(f)
    _same(_read(path, True, monkeypatch), _read(path, False, monkeypatch))


def _shuffled(value, rng):
    if isinstance(value, dict):
        items = list(value.items())
        rng.shuffle(items)
        return {k: _shuffled(v, rng) for k, v in items}
    return [_shuffled(v, rng) for v in value] if isinstance(value, list) else value


def test_fast_path_takes_any_layout_of_the_schema(tmp_path):
    """Our writer's lines, json.dumps' (spaces), shuffled keys, 17-digit floats, CRLF, no last
    newline, missing optional fields, unknown scalar fields: all taken, all read alike."""
    rng = np.random.default_rng(4)
    parser, general = BodyLineParser(32), _General(tmp_path, K4ABT32)
    path = tmp_path / "s.bodies.jsonl"
    with BodiesJsonlWriter(path, "s") as w:
        for i in range(30):
            w.write(_random_frame(rng, i))
    lines = path.read_bytes().splitlines(keepends=True)[1:]
    variants = []
    for line in lines:
        rec = orjson.loads(line)
        variants += [line, json.dumps(rec).encode() + b"\n",
                     json.dumps(_shuffled(rec, rng)).encode() + b"\r\n",
                     json.dumps(rec, indent=None, separators=(" , ", " : ")).encode()]
        full = {**rec, "extra": "x", "more": 5, "bodies": [
            {**b, "joint_positions": (np.array(b["joint_positions"]) / 3).tolist()}
            for b in rec["bodies"]]}
        variants.append(json.dumps(full).encode())  # 17 significant digits
        minimal = {"timestamp_usec": rec["timestamp_usec"], "bodies": [
            {"body_id": b["body_id"], "joint_positions": b["joint_positions"]}
            for b in rec["bodies"]]}
        variants.append(orjson.dumps(minimal) + b"\n")
    for line in variants:
        fast = parser.parse(line)
        assert fast is not None, line[:200]
        _same_frame(fast, general(line))
    # and leaves to the general path what it does not take
    assert parser.parse(lines[0].replace(b"[", b"[null,", 1)) is None
    assert parser.parse(b'{"timestamp_usec":1,"frame_id":0,"bodies":[],"more":[1]}') is None
    assert parser.parse(b'{"timestamp_usec":1.0,"frame_id":0,"bodies":[]}') is None
    assert parser.parse(b"[1, 2]") is None and parser.parse(b"{") is None
    assert parser.parse(lines[0]) is not None  # after all that, the parser still works


def _canonical_line(rng) -> bytes:
    f = BodyFrame(123456, 9, np.array([3, 11]), np.round(rng.normal(0, 900, (2, 32, 3)), 2),
                  np.round(rng.normal(0, 0.5, (2, 32, 4)), 4), np.full((2, 32), 2, np.uint8))
    from kinfuse.io.bodies_jsonl import frame_line

    return frame_line(f) + b"\n"


# Targeted breakages of one number or one bracket: (old bytes, new bytes, occurrence)
_EDITS = [
    (b'"timestamp_usec":123456', b'"timestamp_usec":123456.0'),
    (b'"timestamp_usec":123456', b'"timestamp_usec":-0'),
    (b'"timestamp_usec":123456', b'"timestamp_usec":0123456'),
    (b'"timestamp_usec":123456', b'"timestamp_usec":99999999999999999999999'),
    (b'"frame_id":9', b'"frame_id":9.5'),
    (b'"body_id":3', b'"body_id":3.0'),
    (b'"body_id":3', b'"body_id":3.5'),
    (b'"body_id":3', b'"body_id":-3'),
    (b'"body_id":3', b'"body_id":1152921504606846976'),
    (b'"body_id":3', b'"body_id":"3"'),
    (b'"joint_confidences":[2', b'"joint_confidences":[4'),
    (b'"joint_confidences":[2', b'"joint_confidences":[-1'),
    (b'"joint_confidences":[2', b'"joint_confidences":[2.5'),
    (b'"joint_confidences":[2', b'"joint_confidences":[2.0'),
    (b'"joint_confidences":[2', b'"joint_confidences":[-0'),
    (b'"joint_confidences":[2,', b'"joint_confidences":['),
    (b'"joint_confidences":[2,', b'"joint_confidences":[2,2,'),
    (b'"joint_positions":[[', b'"joint_positions":[[-'),
    (b'"joint_positions":[[', b'"joint_positions":[[.'),
    (b'"joint_positions":[[', b'"joint_positions":[[0'),
    (b'"joint_positions":[[', b'"joint_positions":[[1e3,'),
    (b'"joint_positions":[[', b'"joint_positions":[[null,'),
    (b'"joint_positions":[[', b'"joint_positions":[[1,2,3],['),
    (b'"joint_positions":[[', b'"joint_positions":[[,'),
    (b'"joint_orientations":[[', b'"joint_orientations":[[1,'),
    (b'"joint_orientations":[[', b'"joint_orientations":[[1.2.3,'),
    (b'"joint_orientations":', b'"joint_orientation":'),
    (b'],[', b'],[['),
    (b'],[', b','),
    (b'],[', b',1],['),
    (b'},{', b',{'),
    (b'},{', b'};{'),
    (b'},{', b'}]{'),
    (b'],[', b'] ['),
    (b'],[', b'];['),
    (b'"joint_confidences":[2,', b'"joint_confidences":[2;'),
    (b'"bodies":[', b'"bodies":[[]'),
    (b'{"timestamp_usec"', b'{"timestamp_usec":1,"timestamp_usec"'),
    (b"\n", b"\r\n"),
    (b"\n", b" \n"),
    (b"\n", b""),
]


@pytest.mark.parametrize("old,new", _EDITS)
def test_malformed_lines_behave_as_on_the_general_path(tmp_path, monkeypatch, old, new):
    rng = np.random.default_rng(5)
    line = _canonical_line(rng)
    assert old in line
    bad = line.replace(old, new, 1)
    path = tmp_path / "s.bodies.jsonl"
    header = orjson.dumps({"kinfuse": "bodies", "version": 1, "sensor": "s"}) + b"\n"
    path.write_bytes(header + line + bad + (line if new.endswith(b"\n") else b""))
    _same(_read(path, True, monkeypatch), _read(path, False, monkeypatch))


def test_random_corruptions_behave_as_on_the_general_path(tmp_path, monkeypatch):
    rng = np.random.default_rng(8)
    line = _canonical_line(rng)
    header = orjson.dumps({"kinfuse": "bodies", "version": 1, "sensor": "s"}) + b"\n"
    alphabet = b'-.0123456789,[]{}":e '
    path = tmp_path / "s.bodies.jsonl"
    for k in range(150):
        i = int(rng.integers(0, len(line) - 1))
        what = k % 3
        if what == 0:
            bad = line[:i] + line[i + 1:]
        else:
            c = bytes([alphabet[int(rng.integers(0, len(alphabet)))]])
            bad = line[:i] + c + line[i + (what == 2):]
        path.write_bytes(header + bad + line)
        _same(_read(path, True, monkeypatch), _read(path, False, monkeypatch))


def test_fast_path_frames_are_writable(tmp_path):
    """Readers' users may edit frames in place (as with the general path's arrays)."""
    rng = np.random.default_rng(9)
    line = _canonical_line(rng)
    f = BodyLineParser(32).parse(line)
    for a in (f.ids, f.positions_mm, f.quat_wxyz, f.confidence):
        assert a.flags.writeable
    f.positions_mm[0, 0] = 1.0
    assert f.positions_mm[0, 0].tolist() == [1.0, 1.0, 1.0]


# --- fuzz: every line the fast path takes reads bit for bit as on the general path -----------

_FLOAT_SPECIALS = [
    "-0", "-0.0", "0", "0.0", "0e0", "-0e-0", "0.000", "-0E+7", str(2**53), str(2**53 + 1),
    "9007199254740993.0", "900719925474099.3", "9007199254740.993e3", "1e22", "1e23", "1e-22",
    "1e-23", "-123e-24", "123456789012345678", "1234567890123456789", "0.123456789012345678",
    "0.1234567890123456789", "12345678901234567890", "4.9e-324", "1.7976931348623157e308",
    "1e400", "0e99999999", "1.5000000000000000", "1.50000000000000000000", "00", "01.5", "1.",
    ".5", "+1", "--1", "1e", "1e+", "1e-", "1.e5", "NaN", "null", "Infinity", "-Infinity",
    "0x10", "1_0", "true", '"1"', "[1]", "", "1 ", " 1", "1.5.5", "1e5e5", "-", "2.5E-3",
    "9999999999999999999", "-9999999999999999999.5", "0.9999999999999999999",  # int64 wraps
    "99999999999999999999999", "18446744073709551621",
]
_INT_SPECIALS = ["-0", "0", str(2**63 - 1), str(-2**63), str(2**63), str(10**18 - 1), str(10**18),
                 str(-10**18 + 1), "1.0", "1e3", "3.5", "-3", "true", "null", '"3"', "00", "+3",
                 "9999999999999999999", "18446744073709551621"]
_CONF_SPECIALS = ["4", "-1", "-0", "2.0", "1e0", "255", "256", "00", "01", "null", "true", "3.0"]
_NUMBER = re.compile(r"-?(0|[1-9][0-9]*)(\.[0-9]+)?([eE][+-]?[0-9]+)?\Z")


def _float_text(rng, short: bool, top: int = 17) -> str:
    """A number as some JSON writer may print it (shortest, fixed, exponent forms); short:
    rounded to a few significant digits, as a writer of rounded values prints them. `top`:
    scales below 10^top (the plausible bounds' scale keeps most lines in the fast domain)."""
    x = float(rng.normal(0, 10.0 ** (rng.integers(-7, min(9, top)) if short
                                     else rng.integers(-9, top))))
    digits = int(rng.integers(0, 9 if short else 19))
    if short:
        x = float(f"{x:.{digits}g}")
    if rng.random() < 0.05:
        x = -0.0
    style = int(rng.integers(0, 5))
    if style == 0:
        return orjson.dumps(x).decode()  # shortest round trip, e.g. 1e-06 for tiny numbers
    if style == 1:
        return repr(x)  # Python's: 1e-06, 1.5e+16
    if style == 2:
        return f"{x:.{digits}f}"  # .0f is integer syntax ("-0" included)
    if style == 3:
        return f"{x:.{digits}{'eE'[int(rng.integers(0, 2))]}}"
    return str(int(x)) if abs(x) < 1e18 else "1"


def _in_fast_domain(text: str, kind: str) -> bool:
    """Whether the fast path must take this number (an oracle written independently): JSON's
    number grammar (spaces around it are JSON whitespace), and a value simdjson holds
    (integers in 64 bits, finite doubles)."""
    text = text.strip(" ")
    match = _NUMBER.match(text)
    if not match:
        return False
    if kind == "conf":
        return text in ("0", "-0", "1", "2", "3")
    integral = not match.group(2) and not match.group(3)
    if kind == "ts":  # timestamps: integers in the plausible range (kinfuse.io.values)
        return integral and -10**16 <= int(text) <= 10**16
    if kind == "int":
        return integral and -2**63 <= int(text) < 2**63
    if integral and not -2**63 <= int(text) < 2**64:
        return False
    # positions and orientations: finite, within the plausible bounds (kinfuse.io.values)
    return math.isfinite(float(text)) and abs(float(text)) <= (
        POSITION_LIMIT_MM if kind == "pos" else ORIENTATION_LIMIT)


def _line(rng, J: int, specials: int) -> tuple[bytes, bool]:
    """A line in the writer's layout, `specials` of its numbers replaced by odd ones; and
    whether the fast path must take it."""
    n = int(rng.integers(0, 4))
    short = rng.random() < 0.7
    slots = [("ts", str(int(rng.integers(-10**15, 10**15)))), ("int", str(int(rng.integers(0, 99))))]
    for _ in range(n):
        slots.append(("int", str(int(rng.integers(-2**40, 2**40)))))
        slots += [("pos", _float_text(rng, short, 5)) for _ in range(3 * J)]
        slots += [("quat", _float_text(rng, short, 2)) for _ in range(4 * J)]
        slots += [("conf", str(int(rng.integers(0, 4)))) for _ in range(J)]
    for _ in range(specials):
        k = int(rng.integers(0, len(slots)))
        kind = slots[k][0]
        pool = {"int": _INT_SPECIALS, "ts": _INT_SPECIALS, "pos": _FLOAT_SPECIALS,
                "quat": _FLOAT_SPECIALS, "conf": _CONF_SPECIALS}[kind]
        slots[k] = (kind, pool[int(rng.integers(0, len(pool)))])
    take = all(_in_fast_domain(t, kind) for kind, t in slots)
    texts = iter(t for _, t in slots)
    ts, fid = next(texts), next(texts)
    bodies = []
    for _ in range(n):
        bid = next(texts)
        pos = ",".join("[" + ",".join(next(texts) for _ in range(3)) + "]" for _ in range(J))
        quat = ",".join("[" + ",".join(next(texts) for _ in range(4)) + "]" for _ in range(J))
        conf = ",".join(next(texts) for _ in range(J))
        bodies.append(f'{{"body_id":{bid},"joint_positions":[{pos}],"joint_orientations":'
                      f'[{quat}],"joint_confidences":[{conf}]}}')
    line = f'{{"timestamp_usec":{ts},"frame_id":{fid},"bodies":[{",".join(bodies)}]}}\n'
    return line.encode(), take


def _oddly_laid_out(rng, line: bytes) -> tuple[bytes, bool]:
    """The same frame in another layout; and whether the fast path must still take it."""
    edits = [(b",", b", ", True), (b":", b": ", True), (b"\n", b"\r\n", True), (b"\n", b"", True),
             (b"\n", b" \n", True), (b'"frame_id"', b'"frame_id" ', True),
             (b"[", b"[ ", True), (b"]}", b"] }", True),
             (b'{"timestamp_usec"', b'{"extra":1,"timestamp_usec"', True),
             (b'"joint_confidences"', b'"joint_confidences2"', False)]
    old, new, take = edits[int(rng.integers(0, len(edits)))]
    return line.replace(old, new, int(rng.integers(1, 3))), take


class _General:
    """The general path on one line: the frame, or why it is refused."""

    def __init__(self, tmp_path, js):
        path = tmp_path / "header.bodies.jsonl"
        path.write_bytes(orjson.dumps({"kinfuse": "bodies", "version": 1, "sensor": "s",
                                       "joint_set": js.name}) + b"\n")
        self.stream = BodiesJsonlReader(path)
        self.J = js.n_joints

    def __call__(self, line: bytes):
        try:
            rec = orjson.loads(line)
        except orjson.JSONDecodeError:
            return "not JSON"
        before = self.stream.dropped_joints
        try:
            frame = frame_from_record(self.stream, rec, "line 2", 0, self.J)
        except FormatError as e:
            return str(e)
        return frame, self.stream.dropped_joints - before


def _same_frame(fast: BodyFrame, general):
    assert not isinstance(general, str), general
    frame, dropped = general
    assert dropped == 0
    assert type(fast.timestamp_usec) is int and type(fast.frame_id) is int
    _same(([fast], [], 0), ([frame], [], 0))


def test_fuzzed_lines_fast_path_is_the_general_path_bit_for_bit(tmp_path):
    js = KINECT_V2_25
    rng = np.random.default_rng(11)
    parser, general = BodyLineParser(js.n_joints), _General(tmp_path, js)
    taken = must = 0
    for k in range(600):
        line, take = _line(rng, js.n_joints, [0, 0, 1, 2, 5][k % 5])
        if k % 7 == 6:
            odd, still = _oddly_laid_out(rng, line)
            take = take and (still or odd == line)
            line = odd
        fast = parser.parse(line)
        assert (fast is not None) == take, line  # the oracle: exactly the fast domain is taken
        if fast is not None:
            _same_frame(fast, general(line))
            taken += 1
        must += take
    assert taken == must and taken > 150


def test_randomly_corrupted_lines_fast_path_is_the_general_path(tmp_path):
    js = KINECT_V2_25
    rng = np.random.default_rng(12)
    parser, general = BodyLineParser(js.n_joints), _General(tmp_path, js)
    alphabet = b'-+.0123456789,[]{}":eE \n\x00x'
    taken = 0
    for _ in range(1500):
        line, _take = _line(rng, js.n_joints, 0)
        b = bytearray(line)
        for _ in range(int(rng.integers(1, 4))):
            i = int(rng.integers(0, len(b)))
            what = int(rng.integers(0, 3))
            c = alphabet[int(rng.integers(0, len(alphabet)))]
            if what == 0:
                del b[i]
            elif what == 1:
                b[i] = c
            else:
                b.insert(i, c)
        fast = parser.parse(bytes(b))
        if fast is not None:
            _same_frame(fast, general(bytes(b)))
            taken += 1
    assert taken > 50  # digit-for-digit changes stay valid: the comparison is exercised


@pytest.mark.parametrize("kind", ["int", "float", "conf"])
def test_each_odd_number_alone_is_taken_exactly_when_it_should_be(tmp_path, kind):
    """Every odd number in every kind of slot of an otherwise clean line: taken iff in the
    fast path's domain, and then read as the general path reads it."""
    js = KINECT_V2_25
    parser, general = BodyLineParser(js.n_joints), _General(tmp_path, js)
    rng = np.random.default_rng(13)
    pool = {"int": _INT_SPECIALS, "float": _FLOAT_SPECIALS, "conf": _CONF_SPECIALS}[kind]
    line, take = _line(rng, js.n_joints, 0)
    while not take or b'"body_id"' not in line:
        line, take = _line(rng, js.n_joints, 0)
    slots = {"int": [b'"timestamp_usec":', b'"frame_id":', b'"body_id":'],
             "float": [b'"joint_positions":[[', b'"joint_orientations":[['],
             "conf": [b'"joint_confidences":[']}[kind]
    for text in pool:
        for key in slots:
            at = line.index(key) + len(key)
            end = at
            while line[end:end + 1] not in (b",", b"]"):
                end += 1
            odd = line[:at] + text.encode() + line[end:]
            fast = parser.parse(odd)
            slot = "ts" if key == b'"timestamp_usec":' else kind
            if kind == "float":
                slot = "pos" if key == b'"joint_positions":[[' else "quat"
            assert (fast is not None) == _in_fast_domain(text, slot), (text, key)
            if fast is not None:
                _same_frame(fast, general(odd))


@pytest.mark.parametrize("value", ['"' + "x" * 32 + '"', "{" + ",".join(f'"{i}":[1,2,3]' for i in range(32)) + "}",
                                   "5", "null", "true", "[]"])
def test_joint_fields_of_another_type_go_to_the_general_path(tmp_path, monkeypatch, value):
    rng = np.random.default_rng(14)
    line = _canonical_line(rng)
    at = line.index(b'"joint_positions":') + len(b'"joint_positions":')
    end = line.index(b',"joint_orientations"', at)
    bad = line[:at] + value.encode() + line[end:]
    assert BodyLineParser(32).parse(bad) is None
    path = tmp_path / "s.bodies.jsonl"
    header = orjson.dumps({"kinfuse": "bodies", "version": 1, "sensor": "s"}) + b"\n"
    path.write_bytes(header + line + bad)
    _same(_read(path, True, monkeypatch), _read(path, False, monkeypatch))


def _ragged(line: bytes, field: bytes, body: int, joints: tuple[int, int]) -> bytes:
    """Move the last value of joint `joints[1]` of `field` into joint `joints[0]` (of the
    `body`-th body): the same count of numbers and of brackets, ragged joints."""
    rec = orjson.loads(line)
    arr = rec["bodies"][body][field.decode()]
    a, b = joints
    arr[a].append(arr[b].pop())
    return orjson.dumps(rec) + b"\n"


@pytest.mark.parametrize("field, joints", [(b"joint_positions", (0, 1)),
                                           (b"joint_positions", (31, 0)),
                                           (b"joint_orientations", (3, 17))])
def test_ragged_joints_are_left_to_the_general_path(tmp_path, monkeypatch, field, joints):
    """`[x,y,z,w],[x,y]` has the same numbers and brackets as two joints: the fast path must
    not repack it into shifted coordinates; the general path names the line and the shape."""
    rng = np.random.default_rng(11)
    frame = _random_frame(rng, 0)
    while len(frame.ids) < 2:
        frame = _random_frame(rng, 1)
    from kinfuse.io.bodies_jsonl import frame_line

    line = frame_line(frame) + b"\n"
    parser = BodyLineParser(32)
    assert parser.parse(line) is not None
    for bad in (_ragged(line, field, 0, joints), _ragged(line, field, 1, joints)):
        assert parser.parse(bad) is None
        assert parser.parse(json.dumps(orjson.loads(bad)).encode()) is None  # spaces too
        path = tmp_path / "s.bodies.jsonl"
        header = orjson.dumps({"kinfuse": "bodies", "version": 1, "sensor": "s"}) + b"\n"
        path.write_bytes(header + line + bad)
        message = _read(path, True, monkeypatch)
        assert isinstance(message, str) and "line 3" in message and "32x" in message, message
        _same(message, _read(path, False, monkeypatch))


@pytest.mark.parametrize("field", [b"joint_positions", b"joint_orientations",
                                   b"joint_confidences"])
def test_joint_counts_ragged_across_bodies_are_left_to_the_general_path(tmp_path, monkeypatch,
                                                                        field):
    """One joint moved from the second body to the first (J + 1 and J - 1 entries): the line's
    totals are a valid frame's, so only a per-body count tells; a flat confidence array has no
    brackets per joint to count (the fast path took such lines, misreading every joint of the
    first body after the moved one)."""
    rng = np.random.default_rng(12)
    frame = _random_frame(rng, 0)
    while len(frame.ids) < 2:
        frame = _random_frame(rng, 1)
    from kinfuse.io.bodies_jsonl import frame_line

    line = frame_line(frame) + b"\n"
    rec = orjson.loads(line)
    rec["bodies"][0][field.decode()].append(rec["bodies"][1][field.decode()].pop())
    bad = orjson.dumps(rec) + b"\n"
    parser = BodyLineParser(32)
    assert parser.parse(line) is not None
    assert parser.parse(bad) is None
    assert parser.parse(json.dumps(rec).encode()) is None
    path = tmp_path / "s.bodies.jsonl"
    header = orjson.dumps({"kinfuse": "bodies", "version": 1, "sensor": "s"}) + b"\n"
    path.write_bytes(header + line + bad)
    message = _read(path, True, monkeypatch)
    assert isinstance(message, str) and "line 3" in message and field.decode() in message, message
    _same(message, _read(path, False, monkeypatch))
