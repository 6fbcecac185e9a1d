"""NTU RGB+D .skeleton: units, axes, tracking states, ids, timestamps, truncation, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from kinfuse.errors import FormatError
from kinfuse.geometry import quat_to_matrix
from kinfuse.io.ntu import FRAME_USEC, NtuReader
from kinfuse.skeleton import KINECT_V2_25, Confidence

FIXTURE = "fmt_ntu.skeleton"


def read_all(path, **kw):
    with NtuReader(path, **kw) as r:
        return r, list(r)


def raw_joints(path, frame, body):
    """The fixture's joint rows for one body, parsed independently of the reader."""
    lines = path.read_text().splitlines()
    i = 1
    for f in range(frame + 1):
        n = int(lines[i])
        i += 1
        for b in range(n):
            rows = np.array([line.split() for line in lines[i + 2:i + 27]], dtype=float)
            if (f, b) == (frame, body):
                return rows
            i += 27
    raise AssertionError("no such body")


def test_reads_the_fixture(data_dir):
    reader, frames = read_all(data_dir / FIXTURE)
    info = reader.info
    assert info.joint_set is KINECT_V2_25 and info.format == "ntu"
    assert info.sensor == "fmt_ntu"
    assert info.has_timestamps is False and info.rate_hz == 30.0
    assert [f.n_bodies for f in frames] == [1, 2, 0]
    assert [f.timestamp_usec for f in frames] == [0, FRAME_USEC, 2 * FRAME_USEC]
    assert [f.frame_id for f in frames] == [0, 1, 2]
    assert info.extra["tracking_ids"] == {0: 72057594037931101, 1: 72057594037931107}
    np.testing.assert_array_equal(frames[1].ids, [0, 1])
    assert reader.warnings == []


def test_metres_become_mm_in_the_depth_camera_convention(data_dir):
    _, frames = read_all(data_dir / FIXTURE)
    raw = raw_joints(data_dir / FIXTURE, 1, 1)
    pos = frames[1].positions_mm[1]
    # Kinect v2: x to the sensor's left, y up; depth camera: x right, y down; z unchanged
    np.testing.assert_allclose(pos, raw[:, :3] * [-1000, -1000, 1000])
    head, foot = KINECT_V2_25.index("Head"), KINECT_V2_25.index("FootLeft")
    assert pos[head, 1] < pos[foot, 1]  # y down: the head is above the feet


def test_orientations_are_rotated_with_the_axes(data_dir):
    _, frames = read_all(data_dir / FIXTURE)
    raw = raw_joints(data_dir / FIXTURE, 0, 0)
    q_raw = raw[:, 7:11]
    q = frames[0].quat_wxyz[0]
    has = np.linalg.norm(q_raw, axis=1) > 0
    R_flip = np.diag([-1.0, -1.0, 1.0])
    np.testing.assert_allclose(quat_to_matrix(q[has]), R_flip @ quat_to_matrix(q_raw[has]),
                               atol=1e-6)
    np.testing.assert_array_equal(q[~has], np.tile([1.0, 0, 0, 0], (int((~has).sum()), 1)))
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0)


def test_tracking_states_map_to_confidence(data_dir):
    _, frames = read_all(data_dir / FIXTURE)
    assert frames[0].confidence[0, 11] == Confidence.LOW  # inferred
    assert frames[1].confidence[1, 19] == Confidence.NONE  # not tracked
    assert (np.delete(frames[0].confidence[0], 11) == Confidence.MEDIUM).all()


def test_sensor_can_be_given(data_dir):
    reader, _ = read_all(data_dir / FIXTURE, sensor="kinect2")
    assert reader.info.sensor == "kinect2"


@pytest.mark.parametrize("cut_line, frames_read, lost", [(-3, 1, 2), (3 + 27 + 1 + 5, 1, 2),
                                                         (2, 0, 3), (-1, 2, 1)])
def test_truncated_file_yields_complete_frames_and_counts_the_lost(data_dir, tmp_path, cut_line,
                                                                   frames_read, lost):
    lines = (data_dir / FIXTURE).read_bytes().splitlines(keepends=True)
    path = tmp_path / "cut.skeleton"
    path.write_bytes(b"".join(lines[:cut_line]))
    reader, frames = read_all(path)
    assert len(frames) == frames_read
    assert len(reader.warnings) == 1 and f"{lost} frame" in reader.warnings[0]


def test_cut_mid_line_is_truncation_not_an_error(data_dir, tmp_path):
    data = (data_dir / FIXTURE).read_bytes()
    path = tmp_path / "cut.skeleton"
    path.write_bytes(data[: len(data) - 200])  # inside a joint line of the last body
    reader, frames = read_all(path)
    assert len(frames) == 1
    assert "2 frames lost" in reader.warnings[0]


def corrupt(data_dir, tmp_path, line_no, new):
    lines = (data_dir / FIXTURE).read_text().splitlines()
    lines[line_no - 1] = new
    path = tmp_path / "bad.skeleton"
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.parametrize(
    "line_no, new, message",
    [
        (1, "three", "line 1: expected the frame count"),
        (2, "x", "line 2: expected the body count"),
        (3, "72057594037931101 0 1 1", "line 3: expected a body line of 10 values"),
        (4, "20", "line 4: expected 25 joints (Kinect v2), got 20"),
        (9, "0.1 0.2 0.3", "line 9: expected 12 joint values"),
        (9, "0.1 0.2 0.3 1 1 1 1 0 0 0 0 7", "trackingState must be 0, 1 or 2"),
        (9, "0.1 0.2 abc 1 1 1 1 0 0 0 0 2", "joint values must be numbers"),
        (3, "1.5e3 0 1 1 1 1 0 0.02 0.05 2", "bodyID must be an integer"),
    ],
)
def test_malformed_input_names_the_line(data_dir, tmp_path, line_no, new, message):
    with pytest.raises(FormatError) as e:
        read_all(corrupt(data_dir, tmp_path, line_no, new))
    assert message in str(e.value)


def test_data_after_the_declared_frames_is_rejected(data_dir, tmp_path):
    path = tmp_path / "extra.skeleton"
    path.write_bytes((data_dir / FIXTURE).read_bytes() + b"\n1\n")
    with pytest.raises(FormatError, match="after the 3 declared frames"):
        read_all(path)


def test_empty_and_missing_files(tmp_path):
    path = tmp_path / "empty.skeleton"
    path.write_bytes(b"")
    with pytest.raises(FormatError, match="line 1: empty file"):
        NtuReader(path)
    with pytest.raises(FormatError, match="file not found"):
        NtuReader(tmp_path / "nope.skeleton")


def test_crlf_line_endings(data_dir, tmp_path):
    path = tmp_path / "crlf.skeleton"
    path.write_bytes((data_dir / FIXTURE).read_bytes().replace(b"\n", b"\r\n"))
    _, frames = read_all(path)
    assert [f.n_bodies for f in frames] == [1, 2, 0]


def test_nan_joints_are_dropped_and_counted(data_dir, tmp_path):
    path = corrupt(data_dir, tmp_path, 9, "nan 0.2 3.1 1 1 1 1 0 0 0 0 2")  # frame 0, joint 4
    reader, frames = read_all(path)
    assert reader.dropped_joints == 1
    assert any("dropped 1 NaN" in w for w in reader.warnings)
    assert frames[0].confidence[0, 4] == Confidence.NONE
    np.testing.assert_array_equal(frames[0].positions_mm[0, 4], 0.0)
