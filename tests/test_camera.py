"""Camera models against values the Azure Kinect SDK computes for the real calibration in data/."""

import json
from pathlib import Path

import av
import numpy as np
import pytest

from kinfuse.camera import (
    CameraCalibration,
    Intrinsics,
    depth_to_points,
    normalize_color_resolution,
)
from kinfuse.errors import FormatError

DATA = Path(__file__).parent / "data"


@pytest.fixture(scope="module")
def calib():
    return CameraCalibration.from_file(DATA / "calibration.json")


@pytest.fixture(scope="module")
def depth_frame():
    """The real depth frame, decoded straight from the packet (big-endian uint16)."""
    with av.open(str(DATA / "recording.mkv")) as c:
        stream = next(s for s in c.streams if s.metadata.get("title") == "DEPTH")
        for packet in c.demux(stream):
            if packet.size:
                return np.frombuffer(bytes(packet), dtype=">u2").reshape(576, 640).astype(np.uint16)
    raise AssertionError("no depth packet")


def test_depth_intrinsics_match_sdk(calib):
    d = calib.depth
    assert (d.width, d.height) == (640, 576)
    np.testing.assert_allclose([d.fx, d.fy, d.cx, d.cy],
                               [504.6076, 504.7325, 332.7811, 348.8297], atol=1e-3)
    assert d.metric_radius == pytest.approx(1.74, abs=1e-5)


def test_color_intrinsics_match_sdk(calib):
    c = calib.color
    assert (c.width, c.height) == (1280, 720)
    np.testing.assert_allclose([c.fx, c.fy, c.cx, c.cy],
                               [611.795, 611.927, 639.304, 365.853], atol=1e-3)
    # MetricRadius 0 in the file means "not estimated": the SDK substitutes 1.7.
    assert c.metric_radius == pytest.approx(1.7)


def test_color_2d_to_3d_matches_sdk(calib):
    p_color = calib.color.unproject([250.0, 300.0], 250.0)
    np.testing.assert_allclose(p_color, [-154.5366, -26.1217, 250.0], atol=1e-3)
    np.testing.assert_allclose(calib.color_to_depth_point(p_color),
                               [-122.2909, -45.1774, 243.1953], atol=1e-3)


def test_color_to_depth_point_matches_sdk(calib):
    p = calib.color_to_depth_point([1000.0, 1500.0, 2000.0])
    np.testing.assert_allclose(p, [1031.4664, 1325.8529, 2117.6611], atol=1e-3)
    np.testing.assert_allclose(calib.depth_to_color_point(p), [1000.0, 1500.0, 2000.0], atol=1e-9)


@pytest.mark.parametrize("cam", ["depth", "color"])
def test_project_unproject_round_trip(calib, cam):
    intr: Intrinsics = getattr(calib, cam)
    rng = np.random.default_rng(0)
    pix = rng.uniform([0, 0], [intr.width - 1, intr.height - 1], size=(500, 2))
    depth = rng.uniform(300, 5000, size=500)
    pts, valid = intr.unproject(pix, depth, return_valid=True)
    assert valid.mean() > 0.95
    back, ok = intr.project(pts[valid])
    assert ok.all()
    np.testing.assert_allclose(back, pix[valid], atol=1e-6)
    np.testing.assert_allclose(pts[valid][:, 2], depth[valid])


def test_project_rejects_behind_camera_and_outside_radius(calib):
    _, valid = calib.depth.project([[0, 0, -100.0], [0, 0, 1000.0], [5000.0, 0, 1000.0]])
    assert valid.tolist() == [False, True, False]


def test_unproject_depth_zero_is_invalid(calib):
    pts, valid = calib.depth.unproject([[320, 288], [100, 100]], [0, 1000], return_valid=True)
    assert valid.tolist() == [False, True]
    assert np.isnan(pts[0]).all() and np.isfinite(pts[1]).all()


def test_opencv_model_agrees(calib):
    import cv2

    for intr in (calib.depth, calib.color):
        K, dist = intr.to_opencv()
        pts = np.array([[100.0, -200.0, 1500.0], [-400.0, 300.0, 900.0], [0.0, 0.0, 700.0]])
        ours, _ = intr.project(pts)
        theirs, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, dist)
        np.testing.assert_allclose(ours, theirs.reshape(-1, 2), atol=1e-6)


def test_ray_table_is_cached_and_consistent(calib):
    d = calib.depth
    rays = d.ray_table()
    assert rays.shape == (576, 640, 3) and rays is d.ray_table()
    np.testing.assert_allclose(rays[..., 2][np.isfinite(rays[..., 0])], 1.0)
    p = d.unproject([[17.0, 401.0]], 1000.0)[0]
    np.testing.assert_allclose(rays[401, 17] * 1000.0, p, atol=1e-9)


def test_depth_to_points_on_real_frame(calib, depth_frame):
    assert depth_frame.max() == 3690 and int((depth_frame == 0).sum()) == 86695
    pts = depth_to_points(depth_frame, calib.depth)
    assert pts.shape == (576 * 640 - 86695, 3)
    assert pts.dtype == np.float64
    np.testing.assert_array_equal(pts[:, 2], depth_frame[depth_frame > 0].astype(np.float64))
    # Every point projects back to the pixel it came from.
    vv, uu = np.nonzero(depth_frame)
    back, ok = calib.depth.project(pts[::997])
    assert ok.all()
    np.testing.assert_allclose(back, np.stack([uu, vv], axis=1)[::997], atol=1e-6)
    half = depth_to_points(depth_frame, calib.depth, stride=2)
    assert len(half) == int((depth_frame[::2, ::2] > 0).sum())


def test_depth_to_points_wrong_shape(calib):
    with pytest.raises(ValueError, match="640x576"):
        depth_to_points(np.zeros((288, 320), np.uint16), calib.depth)


@pytest.mark.parametrize("mode,size,crop", [("NFOV_2X2BINNED", (320, 288), (96, 90)),
                                            ("WFOV_2X2BINNED", (512, 512), (0, 0)),
                                            ("WFOV_UNBINNED", (1024, 1024), (0, 0))])
def test_other_depth_modes(calib, mode, size, crop):
    other = CameraCalibration.from_json(calib.raw_json, depth_mode=mode, color_resolution=None)
    d = other.depth
    assert (d.width, d.height) == size
    assert other.color is None
    binned = 512 if "2X2" in mode else 1024
    params = json.loads(calib.raw_json)["CalibrationInformation"]["Cameras"][0]
    cx = params["Intrinsics"]["ModelParameters"][0]
    assert d.cx == pytest.approx(cx * binned - crop[0] - 0.5)


def test_accel_extrinsics(calib):
    T = calib.accel_to_depth
    R = T[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-5)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-5)
    # The accelerometer sits about 51 mm from the depth camera.
    assert np.linalg.norm(T[:3, 3]) == pytest.approx(51.1, abs=0.5)


def test_from_json_inputs_and_modes(calib):
    as_text = CameraCalibration.from_json(calib.raw_json.decode(), "K4A_DEPTH_MODE_NFOV_UNBINNED",
                                          "MJPG_720P")
    as_dict = CameraCalibration.from_json(json.loads(calib.raw_json))
    for c in (as_text, as_dict):
        assert c.depth.fx == calib.depth.fx and c.color.cy == calib.color.cy
    assert as_text.raw_json == calib.raw_json
    assert calib.serial == "001514394512"
    assert normalize_color_resolution("BGRA32_1080P") == "1080P"
    assert normalize_color_resolution("OFF") is None


def test_bad_calibration_names_the_file(tmp_path):
    bad = tmp_path / "cal.json"
    bad.write_text("{not json")
    with pytest.raises(FormatError, match="cal.json"):
        CameraCalibration.from_file(bad)
    bad.write_text('{"CalibrationInformation": {"Cameras": []}}')
    with pytest.raises(FormatError, match="cal.json:CalibrationInformation.Cameras"):
        CameraCalibration.from_file(bad)
    with pytest.raises(FormatError, match="unknown depth mode"):
        CameraCalibration.from_json(b"{}", depth_mode="NFOV_HUGE", path=bad)
