"""The fused and body-stream line writers (orjson of the rounded arrays): valid, deterministic
JSON whose numbers read back as exactly the rounded doubles (-0.0 kept), whatever the arrays'
dtype or memory layout; NaN and infinities as null."""

from __future__ import annotations

import math

import numpy as np
import orjson
import pytest

from kinfuse.io import bodies_jsonl, fused
from kinfuse.io.bodies_jsonl import BodiesJsonlReader, BodiesJsonlWriter
from kinfuse.io.fused import FusedFrame, FusedJsonlWriter, FusedReader
from kinfuse.io.values import ORIENTATION_LIMIT, POSITION_LIMIT_MM, WORLD_POSITION_LIMIT_MM
from kinfuse.skeleton import K4ABT32, KINECT_V2_25, BodyFrame

_NAMES = ["kinect_a", "b", 'quo"te', "back\\slash", "tab\t", "ünï", "", "x" * 40]


def _values(rng, shape, decimals: int, limit: float | None = None) -> np.ndarray:
    """Values that stress rounding: any scale, exact ties, -0.0 and tiny negatives (which
    round to -0.0), integers, values just below and above a rounding boundary. `limit`: stay
    within what a reader takes as plausible (kinfuse.io.values), a 20th of it at 5 sigma."""
    top = 14 - decimals  # |x| * 10^decimals stays below 1e15
    if limit is not None:
        top = min(top, int(np.log10(limit)) - 2)
    scale = 10.0 ** rng.integers(-8, top)
    x = rng.normal(0, scale, shape)
    r = rng.random(shape)
    unit = 10.0 ** -decimals
    x[r < 0.05] = -0.0
    x[(r >= 0.05) & (r < 0.1)] = -unit * 0.3
    ties = (r >= 0.1) & (r < 0.2)
    tie_scale = 1e4 if limit is None else min(1e4, limit / 100)
    x[ties] = (np.round(rng.normal(0, tie_scale, shape)[ties] / unit) + 0.5) * unit
    x[(r >= 0.2) & (r < 0.25)] = np.round(rng.normal(0, min(100, tie_scale), shape)[
        (r >= 0.2) & (r < 0.25)])
    near = (r >= 0.25) & (r < 0.3)
    x[near] = np.nextafter(x[near], np.inf if rng.random() < 0.5 else -np.inf)
    return x


def _fused_frame(rng, js=K4ABT32, plausible: bool = False) -> FusedFrame:
    P, J = int(rng.integers(0, 8)), js.n_joints
    ids = rng.integers(-2**63, 2**63 - 1, P, dtype=np.int64) if rng.random() < 0.2 \
        else rng.integers(0, 1000, P)
    sources = [[(_NAMES[int(rng.integers(0, len(_NAMES)))], int(rng.integers(-5, 2**40)),
                 bool(rng.random() < 0.3)) for _ in range(int(rng.integers(1, 4)))]
               for _ in range(P)]
    limits = (WORLD_POSITION_LIMIT_MM, ORIENTATION_LIMIT) if plausible else (None, None)
    return FusedFrame(int(rng.integers(-10**15, 10**16)), ids,
                      _values(rng, (P, J, 3), 1, limits[0]), _values(rng, (P, J, 4), 5, limits[1]),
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


def test_lines_are_deterministic_single_line_json():
    rng = np.random.default_rng(21)
    for k in range(100):
        frame = _fused_frame(rng, K4ABT32 if k % 2 else KINECT_V2_25)
        line = fused.frame_line(frame)
        assert line.endswith(b"\n") and line.count(b"\n") == 1
        assert fused.frame_line(frame) == line
        rec = orjson.loads(line)
        assert list(rec) == ["timestamp_usec", "bodies"]
        for person, body in zip(range(frame.n_people), rec["bodies"], strict=True):
            assert list(body) == ["id", "joint_positions", "joint_orientations",
                                  "joint_confidences", "sources", "isolated", "relabelled"]
            _same_json(body["joint_positions"], np.round(frame.positions_mm[person], 1).tolist())
            _same_json(body["joint_orientations"], np.round(frame.quat_wxyz[person], 5).tolist())
            assert body["joint_confidences"] == frame.confidence[person].tolist()


def test_body_line_numbers_are_the_rounded_doubles():
    rng = np.random.default_rng(22)
    for _ in range(100):
        f = _fused_frame(rng)
        frame = BodyFrame(f.timestamp_usec, int(rng.integers(0, 10**6)), f.ids,
                          _values(rng, f.positions_mm.shape, 2), _values(rng, f.quat_wxyz.shape, 6),
                          f.confidence)
        line = bodies_jsonl.frame_line(frame)
        assert bodies_jsonl.frame_line(frame) == line and b"\n" not in line
        rec = orjson.loads(line)
        assert (rec["timestamp_usec"], rec["frame_id"]) == (frame.timestamp_usec, frame.frame_id)
        _same_json([b["joint_positions"] for b in rec["bodies"]],
                   np.round(frame.positions_mm, 2).tolist())
        _same_json([b["joint_orientations"] for b in rec["bodies"]],
                   np.round(frame.quat_wxyz, 6).tolist())


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_values_are_written_as_null(bad):
    rng = np.random.default_rng(23)
    frame = _fused_frame(rng)
    while not frame.n_people:
        frame = _fused_frame(rng)
    frame.positions_mm[0, 3, 1] = bad
    assert orjson.loads(fused.frame_line(frame))["bodies"][0]["joint_positions"][3][1] is None
    body = BodyFrame(1, 2, frame.ids, frame.positions_mm, frame.quat_wxyz, frame.confidence)
    rec = orjson.loads(bodies_jsonl.frame_line(body))
    assert rec["bodies"][0]["joint_positions"][3][1] is None


def test_other_dtypes_and_layouts():
    """Views, Fortran order, other dtypes: the same JSON as of C-contiguous copies."""
    rng = np.random.default_rng(24)
    frame = _fused_frame(rng)
    while frame.n_people < 2:
        frame = _fused_frame(rng)
    variants = [
        dict(confidence=frame.confidence.astype(np.int64)),
        dict(positions_mm=frame.positions_mm.astype(np.float32)),
        dict(positions_mm=np.asfortranarray(frame.positions_mm)),
        dict(quat_wxyz=frame.quat_wxyz[:, :, ::-1][:, :, ::-1]),  # a strided view
        dict(ids=frame.ids.astype(np.int32)),
        dict(isolated=np.repeat(frame.isolated, 2)[::2]),
    ]
    for change in variants:
        f = FusedFrame(**{**frame.__dict__, **change})
        ref = FusedFrame(**{**f.__dict__, **{k: np.ascontiguousarray(v)
                                             for k, v in change.items()}})
        assert fused.frame_line(f) == fused.frame_line(ref)
        b = BodyFrame(1, 2, f.ids, f.positions_mm, f.quat_wxyz, f.confidence)
        r = BodyFrame(1, 2, ref.ids, ref.positions_mm, ref.quat_wxyz, ref.confidence)
        assert bodies_jsonl.frame_line(b) == bodies_jsonl.frame_line(r)
    with pytest.raises(ValueError):  # one sources list per person
        fused.frame_line(FusedFrame(**{**frame.__dict__, "sources": frame.sources[:-1]}))


def test_written_files_read_back(tmp_path):
    rng = np.random.default_rng(25)
    frames = [_fused_frame(rng, plausible=True) for _ in range(40)]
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


def test_body_streams_written_read_back_exactly_by_the_fast_reader(tmp_path, monkeypatch):
    """What the body writer writes is read back exactly, every line by the simdjson path."""
    rng = np.random.default_rng(26)
    frames = []
    for i in range(40):
        n = int(rng.integers(0, 5))
        frames.append(BodyFrame(10**12 + i, i, rng.integers(0, 10**6, n),
                                _values(rng, (n, 32, 3), 2, POSITION_LIMIT_MM),
                                _values(rng, (n, 32, 4), 6, ORIENTATION_LIMIT),
                                rng.integers(0, 4, (n, 32)).astype(np.uint8)))
    path = tmp_path / "s.bodies.jsonl"
    with BodiesJsonlWriter(path, "s") as w:
        for f in frames:
            w.write(f)
    taken = []
    parse = bodies_jsonl.BodyLineParser.parse
    monkeypatch.setattr(bodies_jsonl.BodyLineParser, "parse",
                        lambda self, *a: taken.append(parse(self, *a)) or taken[-1])
    with BodiesJsonlReader(path) as r:
        back = list(r)
    assert len(taken) == len(frames) and all(t is not None for t in taken)
    for f, b in zip(frames, back, strict=True):
        for got, want in ((b.positions_mm, np.round(f.positions_mm, 2)),
                          (b.quat_wxyz, np.round(f.quat_wxyz, 6))):
            np.testing.assert_array_equal(got, want)
            np.testing.assert_array_equal(np.signbit(got), np.signbit(want))
