"""Body stream JSONL: round trip, malformed input, truncation, NaN joints, stdin and follow."""

from __future__ import annotations

import io
import sys

import numpy as np
import orjson
import pytest

from kinfuse.errors import FormatError
from kinfuse.io.base import frame_from_bodies
from kinfuse.io.bodies_jsonl import BodiesJsonlReader, BodiesJsonlWriter, read_header
from kinfuse.skeleton import K4ABT32, KINECT_V2_25, BodyFrame, Confidence


def random_frame(rng, n_bodies, i=0, J=32):
    pos = rng.normal(0, 400, (n_bodies, J, 3)) + [0, 0, 2500]
    q = rng.normal(size=(n_bodies, J, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    conf = rng.integers(0, 4, (n_bodies, J)).astype(np.uint8)
    return BodyFrame(1_000_000 + i * 33_333, i, np.arange(n_bodies) + 7, pos, q, conf)


def write_stream(path, frames, **kw):
    with BodiesJsonlWriter(path, "cam_a", **kw) as w:
        for f in frames:
            w.write(f)


def read_all(path, **kw):
    with BodiesJsonlReader(path, **kw) as r:
        return r, list(r)


def header_line(**over):
    h = {"kinfuse": "bodies", "version": 1, "sensor": "s", "joint_set": "k4abt32", "units": "mm",
         "frame": "depth_camera"}
    h.update(over)
    return orjson.dumps(h) + b"\n"


def body(J=32, **over):
    b = {"body_id": 1, "joint_positions": [[1.0, 2.0, 3.0]] * J}
    b.update(over)
    return b


def frame_line(bodies, ts=100, fid=0):
    return orjson.dumps({"timestamp_usec": ts, "frame_id": fid, "bodies": bodies}) + b"\n"


def test_round_trip_keeps_every_field(tmp_path):
    rng = np.random.default_rng(1)
    frames = [random_frame(rng, n, i) for i, n in enumerate([2, 0, 1, 3, 2])]
    path = tmp_path / "cam_a.bodies.jsonl"
    write_stream(path, frames, time_offset_usec=-250, frame="depth_camera")
    reader, back = read_all(path)
    assert reader.info.sensor == "cam_a"
    assert reader.info.joint_set is K4ABT32
    assert reader.info.time_offset_usec == -250
    assert read_header(path).sensor == "cam_a"
    assert len(back) == len(frames)
    for a, b in zip(frames, back, strict=True):
        assert (b.timestamp_usec, b.frame_id) == (a.timestamp_usec, a.frame_id)
        np.testing.assert_array_equal(b.ids, a.ids)
        np.testing.assert_allclose(b.positions_mm, a.positions_mm, atol=0.0051)
        np.testing.assert_allclose(b.quat_wxyz, a.quat_wxyz, atol=1e-6)
        np.testing.assert_array_equal(b.confidence, a.confidence)
        assert b.confidence.dtype == np.uint8 and b.positions_mm.shape[1:] == (32, 3)
    assert reader.warnings == [] and reader.dropped_joints == 0
    assert not (tmp_path / "cam_a.bodies.jsonl.partial").exists()


def test_kinect_v2_stream_round_trip(tmp_path):
    rng = np.random.default_rng(2)
    frames = [random_frame(rng, 1, i, J=25) for i in range(3)]
    path = tmp_path / "v2.bodies.jsonl"
    write_stream(path, frames, joint_set_=KINECT_V2_25)
    reader, back = read_all(path)
    assert reader.info.joint_set is KINECT_V2_25
    assert back[2].positions_mm.shape == (1, 25, 3)


def test_writer_rejects_frames_of_another_joint_set(tmp_path):
    rng = np.random.default_rng(3)
    with BodiesJsonlWriter(tmp_path / "x.bodies.jsonl", "x") as w:
        with pytest.raises(ValueError, match="25"):
            w.write(random_frame(rng, 1, J=25))


def test_failed_write_leaves_no_finished_file(tmp_path):
    path = tmp_path / "cam.bodies.jsonl"
    with pytest.raises(RuntimeError), BodiesJsonlWriter(path, "cam") as w:
        w.write(random_frame(np.random.default_rng(0), 1))
        raise RuntimeError("interrupted")
    assert not path.exists()
    assert (tmp_path / "cam.bodies.jsonl.partial").exists()


def test_missing_orientations_and_confidences_default_to_identity_and_medium(tmp_path):
    path = tmp_path / "s.bodies.jsonl"
    path.write_bytes(header_line() + frame_line([body()]))
    _, (frame,) = read_all(path)
    np.testing.assert_array_equal(frame.quat_wxyz[0, :, 0], 1.0)
    assert (frame.confidence == Confidence.MEDIUM).all()


def test_nan_joints_are_dropped_and_counted(tmp_path):
    rng = np.random.default_rng(4)
    f = random_frame(rng, 2)
    f.positions_mm[0, 5] = np.nan
    f.positions_mm[1, 7, 2] = np.inf
    f.quat_wxyz[1, 9, 1] = np.nan
    path = tmp_path / "s.bodies.jsonl"
    write_stream(path, [f])  # NaN and inf are written as JSON null
    reader, (back,) = read_all(path)
    assert reader.dropped_joints == 3
    assert any("dropped 3" in w for w in reader.warnings)
    for b, j in ((0, 5), (1, 7), (1, 9)):
        assert back.confidence[b, j] == Confidence.NONE
        np.testing.assert_array_equal(back.positions_mm[b, j], 0.0)
        np.testing.assert_array_equal(back.quat_wxyz[b, j], [1, 0, 0, 0])
    assert np.isfinite(back.positions_mm).all()
    assert back.confidence[0, 4] == f.confidence[0, 4]


def test_cut_last_line_yields_frames_before_and_warns(tmp_path):
    rng = np.random.default_rng(5)
    path = tmp_path / "s.bodies.jsonl"
    write_stream(path, [random_frame(rng, 2, i) for i in range(4)])
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - 1500])  # cut inside the last frame
    reader, back = read_all(path)
    assert len(back) == 3
    assert reader.lines_lost == 1
    assert len(reader.warnings) == 1 and "line 5" in reader.warnings[0]


def test_bad_json_mid_file_names_the_line(tmp_path):
    path = tmp_path / "s.bodies.jsonl"
    path.write_bytes(header_line() + frame_line([body()]) + b'{"timestamp_usec": 5, "bod\n'
                     + frame_line([body()]))
    with pytest.raises(FormatError, match=r"s\.bodies\.jsonl:line 3: not valid JSON"):
        read_all(path)


@pytest.mark.parametrize(
    "bad_body, message",
    [
        (body(J=31), "32x"),
        (body(joint_positions=[[1.0, 2.0]] * 32), "32x"),
        (body(joint_orientations=[[1.0, 0.0, 0.0]] * 32), "joint_orientations"),
        (body(joint_confidences=[2] * 31), "joint_confidences"),
        (body(joint_confidences=[4] * 32), "levels 0..3"),
        (body(joint_confidences=[-1] * 32), "joint_confidences"),
        ({"joint_positions": [[1.0, 2.0, 3.0]] * 32}, "body_id"),
        (body(joint_positions="abc"), "joint_positions"),
    ],
)
def test_malformed_bodies_name_the_line(tmp_path, bad_body, message):
    path = tmp_path / "s.bodies.jsonl"
    path.write_bytes(header_line() + frame_line([body()]) + frame_line([bad_body]))
    with pytest.raises(FormatError, match="line 3") as e:
        read_all(path)
    assert message in str(e.value)


def test_ragged_bodies_within_a_frame_are_rejected(tmp_path):
    # 31 + 33 joints = 64 = 2 x 32 values in total: the per-body joint count must catch it
    path = tmp_path / "s.bodies.jsonl"
    path.write_bytes(header_line() + frame_line([body(J=31), body(J=33)]))
    with pytest.raises(FormatError, match="line 2"):
        read_all(path)


@pytest.mark.parametrize(
    "first_line, message",
    [
        (b"not json\n", "header is not JSON"),
        (b'{"kinfuse": "fused", "version": 1}\n', "expected a header"),
        (header_line(version=2), "version 2"),
        (header_line(joint_set="coco17"), "unknown joint set 'coco17'"),
        (header_line(units="m"), "units must be mm"),
        (header_line(time_offset_usec="5"), "time_offset_usec"),
    ],
)
def test_bad_header_is_rejected_on_line_1(tmp_path, first_line, message):
    path = tmp_path / "s.bodies.jsonl"
    path.write_bytes(first_line + frame_line([body()]))
    with pytest.raises(FormatError, match="line 1") as e:
        BodiesJsonlReader(path)
    assert message in str(e.value)


@pytest.mark.parametrize(
    "line",
    [b'{"frame_id": 1, "bodies": []}\n', b'{"timestamp_usec": 1.5, "bodies": []}\n',
     b'[1, 2]\n', b'{"timestamp_usec": 1, "bodies": {}}\n'],
)
def test_frames_need_an_integer_timestamp_and_a_body_list(tmp_path, line):
    path = tmp_path / "s.bodies.jsonl"
    path.write_bytes(header_line() + line)
    with pytest.raises(FormatError, match="line 2"):
        read_all(path)


def test_empty_file_is_rejected(tmp_path):
    path = tmp_path / "s.bodies.jsonl"
    path.write_bytes(b"")
    with pytest.raises(FormatError, match="line 1: empty file"):
        BodiesJsonlReader(path)


def test_missing_file_is_a_format_error(tmp_path):
    with pytest.raises(FormatError, match="file not found"):
        BodiesJsonlReader(tmp_path / "nope.bodies.jsonl")


def test_blank_lines_are_skipped_and_line_numbers_stay_true(tmp_path):
    path = tmp_path / "s.bodies.jsonl"
    path.write_bytes(header_line() + b"\n" + frame_line([body()]) + b"\n" + b"{oops}\n")
    with pytest.raises(FormatError, match="line 5"):
        read_all(path)


def test_reads_stdin(monkeypatch):
    data = header_line(sensor="piped") + frame_line([body()], ts=7) + frame_line([], ts=8)
    monkeypatch.setattr(sys, "stdin", type("Stdin", (), {"buffer": io.BytesIO(data)})())
    reader, frames = read_all("-")
    assert reader.info.sensor == "piped"
    assert [f.timestamp_usec for f in frames] == [7, 8]
    assert [f.n_bodies for f in frames] == [1, 0]


def test_follow_waits_for_a_growing_file(tmp_path):
    """Each piece is appended when the reader waits at the end of the file (stop() is polled
    only then): no timing, every wait is the reader's."""
    path = tmp_path / "live.bodies.jsonl"
    path.write_bytes(header_line())
    pieces = []
    for i in range(3):
        line = frame_line([body()], ts=i)
        pieces += [line[:20], line[20:]]  # a half-written line must wait for its end
    waits = []

    def waiting():
        waits.append(len(pieces))
        if pieces:
            with open(path, "ab") as f:
                f.write(pieces.pop(0))
        return False

    reader, frames = read_all(path, follow=True, follow_timeout_s=0.5, poll_s=0.01,
                              stop=waiting)
    assert [f.timestamp_usec for f in frames] == [0, 1, 2]
    assert waits[:6] == [6, 5, 4, 3, 2, 1]  # it waited for every piece, the half lines too
    assert len(reader.warnings) == 1 and "no new data for 0.5 s" in reader.warnings[0]


def test_general_path_reads_every_value():
    """The general frame parser gives the numbers of the bodies, scaled, a null joint dropped."""

    class Stream:
        info = type("Info", (), {"joint_set": K4ABT32, "path": "x"})()
        dropped_joints = 0

    rng = np.random.default_rng(6)
    for n in (1, 2, 6):
        f = random_frame(rng, n)
        bodies = orjson.loads(orjson.dumps(
            [{"body_id": int(i), "joint_positions": p, "joint_orientations": q,
              "joint_confidences": c.astype(int)}
             for i, p, q, c in zip(f.ids, f.positions_mm, f.quat_wxyz, f.confidence, strict=True)],
            option=orjson.OPT_SERIALIZE_NUMPY))
        bodies[0]["joint_positions"][3][1] = None
        fast = frame_from_bodies(Stream(), bodies, 5, 6, "line 2", positions_scale=0.5)
        keep = np.ones((n, 32), bool)
        keep[0, 3] = False  # the null joint: dropped
        want_pos = np.array([[[np.nan if v is None else v for v in j] for j in b["joint_positions"]]
                             for b in bodies]) * 0.5
        np.testing.assert_array_equal(fast.ids, [b["body_id"] for b in bodies])
        np.testing.assert_array_equal(fast.quat_wxyz[keep],
                                      np.array([b["joint_orientations"] for b in bodies])[keep])
        np.testing.assert_array_equal(fast.confidence[keep],
                                      np.array([b["joint_confidences"] for b in bodies])[keep])
        np.testing.assert_array_equal(fast.positions_mm[keep], want_pos[keep])
        assert fast.confidence[0, 3] == Confidence.NONE
        assert fast.positions_mm.dtype == np.float64
