"""The fused and body-stream line writers: the compiled number formatting must give the JSON
that orjson gives of the same records (same keys and order, the same doubles, -0.0 kept), and
leave every frame it cannot write exactly to orjson."""

from __future__ import annotations

import math

import numpy as np
import orjson
import pytest

from kinfuse.io import bodies_jsonl, fused
from kinfuse.io.base import frame_to_record
from kinfuse.io.bodies_jsonl import BodiesJsonlReader, BodiesJsonlWriter
from kinfuse.io.fused import FusedFrame, FusedJsonlWriter, FusedReader, frame_record
from kinfuse.io.json_numbers import bodies_text
from kinfuse.skeleton import K4ABT32, KINECT_V2_25, BodyFrame

_NAMES = ["kinect_a", "b", 'quo"te', "back\\slash", "tab\t", "ünï", "", "x" * 40]


def _values(rng, shape, decimals: int) -> np.ndarray:
    """Values that stress rounding: any scale, exact ties, -0.0 and tiny negatives (which
    round to -0.0), integers, values just below and above a rounding boundary."""
    scale = 10.0 ** rng.integers(-8, 14 - decimals)  # |x| * 10^decimals stays below 1e15
    x = rng.normal(0, scale, shape)
    r = rng.random(shape)
    unit = 10.0 ** -decimals
    x[r < 0.05] = -0.0
    x[(r >= 0.05) & (r < 0.1)] = -unit * 0.3
    ties = (r >= 0.1) & (r < 0.2)
    x[ties] = (np.round(rng.normal(0, 1e4, shape)[ties] / unit) + 0.5) * unit
    x[(r >= 0.2) & (r < 0.25)] = np.round(rng.normal(0, 100, shape)[(r >= 0.2) & (r < 0.25)])
    near = (r >= 0.25) & (r < 0.3)
    x[near] = np.nextafter(x[near], np.inf if rng.random() < 0.5 else -np.inf)
    return x


def _fused_frame(rng, js=K4ABT32) -> FusedFrame:
    P, J = int(rng.integers(0, 8)), js.n_joints
    ids = rng.integers(-2**63, 2**63 - 1, P, dtype=np.int64) if rng.random() < 0.2 \
        else rng.integers(0, 1000, P)
    sources = [[(_NAMES[int(rng.integers(0, len(_NAMES)))], int(rng.integers(-5, 2**40)),
                 bool(rng.random() < 0.3)) for _ in range(int(rng.integers(1, 4)))]
               for _ in range(P)]
    return FusedFrame(int(rng.integers(-10**15, 10**16)), ids, _values(rng, (P, J, 3), 1),
                      _values(rng, (P, J, 4), 5),
                      rng.integers(0, 4, (P, J)).astype(np.uint8), sources,
                      rng.random(P) < 0.3, rng.random(P) < 0.2)


def _same_json(a, b, where="$"):
    """Equal JSON values: same types, dict keys in the same order, floats as doubles (sign of
    zero included)."""
    assert type(a) is type(b), where
    if isinstance(a, dict):
        assert list(a) == list(b), where
        for k in a:
            _same_json(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _same_json(x, y, f"{where}[{i}]")
    elif isinstance(a, float):
        assert a == b and math.copysign(1, a) == math.copysign(1, b), (where, a, b)
    else:
        assert a == b, where


def _orjson_fused(frame: FusedFrame) -> bytes:
    return orjson.dumps(frame_record(frame),
                        option=orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_APPEND_NEWLINE)


def test_fused_line_is_the_json_orjson_writes():
    rng = np.random.default_rng(21)
    for k in range(300):
        frame = _fused_frame(rng, K4ABT32 if k % 2 else KINECT_V2_25)
        line = fused.frame_line(frame)
        # the compiled path was taken (every value here is finite and in range)
        assert bodies_text(frame.ids, frame.positions_mm, frame.quat_wxyz, frame.confidence,
                           1, 5, fused._BODY_KEYS) is not None
        assert line.endswith(b"\n") and line.count(b"\n") == 1
        _same_json(orjson.loads(line), orjson.loads(_orjson_fused(frame)))


def test_body_line_is_the_json_orjson_writes():
    rng = np.random.default_rng(22)
    for _ in range(300):
        f = _fused_frame(rng)
        frame = BodyFrame(f.timestamp_usec, int(rng.integers(0, 10**6)), f.ids,
                          _values(rng, f.positions_mm.shape, 2), _values(rng, f.quat_wxyz.shape, 6),
                          f.confidence)
        line = bodies_jsonl.frame_line(frame)
        assert bodies_text(frame.ids, frame.positions_mm, frame.quat_wxyz, frame.confidence,
                           2, 6, bodies_jsonl._BODY_KEYS) is not None
        _same_json(orjson.loads(line), orjson.loads(
            orjson.dumps(frame_to_record(frame), option=orjson.OPT_SERIALIZE_NUMPY)))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, 1e14, -3e20, 1e300])
def test_frames_it_cannot_write_exactly_are_orjsons(bad):
    """NaN and infinities (orjson: null) and values too large for exact fixed-point digits:
    the whole frame is written by orjson, byte for byte."""
    rng = np.random.default_rng(23)
    frame = _fused_frame(rng)
    while not frame.n_people:
        frame = _fused_frame(rng)
    frame.positions_mm[0, 3, 1] = bad
    assert fused.frame_line(frame) == _orjson_fused(frame)
    frame.positions_mm[0, 3, 1] = 0.0
    frame.quat_wxyz[-1, 0, 0] = bad
    assert fused.frame_line(frame) == _orjson_fused(frame)
    if not np.isfinite(bad):
        assert b"null" in fused.frame_line(frame)
    body = BodyFrame(1, 2, frame.ids, frame.positions_mm, frame.quat_wxyz, frame.confidence)
    assert bodies_jsonl.frame_line(body) == orjson.dumps(
        frame_to_record(body), option=orjson.OPT_SERIALIZE_NUMPY)


def test_other_dtypes_and_layouts():
    rng = np.random.default_rng(24)
    frame = _fused_frame(rng)
    while frame.n_people < 2:
        frame = _fused_frame(rng)
    variants = [
        dict(confidence=frame.confidence.astype(np.int64)),  # orjson's path
        dict(positions_mm=frame.positions_mm.astype(np.float32)),  # rounds in float32: orjson's
        dict(positions_mm=np.asfortranarray(frame.positions_mm)),  # copied, then compiled
        dict(quat_wxyz=frame.quat_wxyz[:, :, ::-1][:, :, ::-1]),  # a strided view
        dict(ids=frame.ids.astype(np.int32)),
        dict(isolated=np.repeat(frame.isolated, 2)[::2]),
    ]
    for change in variants:
        f = FusedFrame(**{**frame.__dict__, **change})
        # orjson itself refuses non-contiguous arrays: its reference is of contiguous copies
        ref = FusedFrame(**{**f.__dict__, **{k: np.ascontiguousarray(v)
                                             for k, v in change.items()}})
        _same_json(orjson.loads(fused.frame_line(f)), orjson.loads(_orjson_fused(ref)))
    listed = [[list(src) for src in person] for person in frame.sources]  # unhashable
    f = FusedFrame(**{**frame.__dict__, "sources": listed})
    assert fused.frame_line(f) == _orjson_fused(f)
    with pytest.raises(ValueError):  # one sources list per person, as orjson's path demands
        fused.frame_line(FusedFrame(**{**frame.__dict__, "sources": frame.sources[:-1]}))


def test_written_files_read_back(tmp_path):
    rng = np.random.default_rng(25)
    frames = [_fused_frame(rng) for _ in range(40)]
    path = tmp_path / "f.fused.jsonl"
    w = FusedJsonlWriter(path, K4ABT32, _NAMES)
    for f in frames:
        w.write(f)
    w.commit()
    with FusedReader(path) as r:
        back = list(r)
    for f, b in zip(frames, back, strict=True):
        assert b.timestamp_usec == f.timestamp_usec and b.sources == f.sources
        np.testing.assert_array_equal(b.ids, f.ids)
        for got, want in ((b.positions_mm, np.round(f.positions_mm, 1)),
                          (b.quat_wxyz, np.round(f.quat_wxyz, 5))):
            np.testing.assert_array_equal(got, want)
            np.testing.assert_array_equal(np.signbit(got), np.signbit(want))
        np.testing.assert_array_equal(b.isolated, f.isolated)
        np.testing.assert_array_equal(b.relabelled, f.relabelled)


def test_body_streams_written_by_the_kernel_take_the_fast_reader(tmp_path, monkeypatch):
    """What the body writer writes is read back exactly, and by the compiled reader."""
    rng = np.random.default_rng(26)
    frames = []
    for i in range(40):
        n = int(rng.integers(0, 5))
        frames.append(BodyFrame(10**12 + i, i, rng.integers(0, 10**6, n),
                                _values(rng, (n, 32, 3), 2), _values(rng, (n, 32, 4), 6),
                                rng.integers(0, 4, (n, 32)).astype(np.uint8)))
    path = tmp_path / "s.bodies.jsonl"
    with BodiesJsonlWriter(path, "s") as w:
        for f in frames:
            w.write(f)
    taken = []
    parse = bodies_jsonl.BodyLineParser.parse
    monkeypatch.setattr(bodies_jsonl.BodyLineParser, "parse",
                        lambda self, line: taken.append(parse(self, line)) or taken[-1])
    with BodiesJsonlReader(path) as r:
        back = list(r)
    big = [f.n_bodies and np.abs(np.round(f.positions_mm, 2)).max() >= 2**53 / 100 for f in frames]
    assert sum(t is not None for t in taken) == len(frames) - sum(big)
    for f, b in zip(frames, back, strict=True):
        for got, want in ((b.positions_mm, np.round(f.positions_mm, 2)),
                          (b.quat_wxyz, np.round(f.quat_wxyz, 6))):
            np.testing.assert_array_equal(got, want)
            np.testing.assert_array_equal(np.signbit(got), np.signbit(want))
