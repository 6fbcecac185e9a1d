"""The strict fast path for body-stream lines: it must read exactly what the general path reads,
and leave every line it does not take (or that is malformed) to the general path."""

from __future__ import annotations

import numpy as np
import orjson
import pytest

from kinfuse.errors import FormatError
from kinfuse.io.bodies_jsonl import BodiesJsonlReader, BodiesJsonlWriter
from kinfuse.io.body_lines import BodyLineParser
from kinfuse.skeleton import K4ABT32, KINECT_V2_25, BodyFrame


def _random_frame(rng, i: int, J: int = 32) -> BodyFrame:
    n = int(rng.integers(0, 8))
    scale = rng.choice([1e-7, 1e-3, 1.0, 400.0, 1e6])  # tiny values print with exponents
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
            m.setattr(BodyLineParser, "parse", lambda self, line: None)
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


def test_fast_path_takes_the_lines_our_writer_writes(tmp_path):
    rng = np.random.default_rng(4)
    parser = BodyLineParser(32)
    path = tmp_path / "s.bodies.jsonl"
    with BodiesJsonlWriter(path, "s") as w:
        for i in range(50):
            f = _random_frame(rng, i)
            f.positions_mm[...] = np.round(f.positions_mm, 0) + 0.25  # no exponents
            f.quat_wxyz[...] = 0.5
            w.write(f)
    lines = path.read_bytes().splitlines(keepends=True)[1:]
    assert all(parser.parse(line) is not None for line in lines)
    # and leaves other layouts to the general path
    assert parser.parse(lines[0].replace(b",", b", ")) is None
    assert parser.parse(lines[0].rstrip(b"\n")) is None
    assert parser.parse(b'{"frame_id":0,"timestamp_usec":1,"bodies":[]}\n') is None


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
