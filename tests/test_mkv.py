"""The MKV reader on the real Azure Kinect recording in data/ (written by k4arecorder).

Facts checked (from FFmpeg and the Azure Kinect SDK, see the project's shared data notes):
container tags title "Azure Kinect", K4A_DEPTH_DELAY_NS=0, K4A_WIRED_SYNC_MODE=STANDALONE,
K4A_COLOR_FIRMWARE_VERSION=1.6.110, K4A_DEPTH_FIRMWARE_VERSION=1.6.79,
K4A_DEVICE_SERIAL_NUMBER=001514394512, K4A_START_OFFSET_NS=336277000; COLOR MJPG_720P 1280x720;
DEPTH NFOV_UNBINNED and IR ACTIVE, b16g 640x576; IMU S_K4A/IMU; calibration.json attached;
one capture: depth max 3690, 86,695 zero pixels, block pts 463945 us -> device time 800222 us;
one IMU sample at 336277000 ns with |acc| = 9.87 m/s^2.
"""

import json
import types
from pathlib import Path

import numpy as np
import pytest

from kinfuse.errors import FormatError
from kinfuse.io.mkv import MkvReader, scan_structure

DATA = Path(__file__).parent / "data"
REC = DATA / "recording.mkv"


@pytest.fixture(scope="module")
def reader():
    with MkvReader(REC) as r:
        yield r


def test_container_tags(reader):
    t = reader.tags
    assert t["title"] == "Azure Kinect"
    assert t["K4A_DEPTH_DELAY_NS"] == "0"
    assert t["K4A_WIRED_SYNC_MODE"] == "STANDALONE"
    assert t["K4A_COLOR_FIRMWARE_VERSION"] == "1.6.110"
    assert t["K4A_DEPTH_FIRMWARE_VERSION"] == "1.6.79"
    assert t["K4A_DEVICE_SERIAL_NUMBER"] == "001514394512"
    assert t["K4A_START_OFFSET_NS"] == "336277000"
    assert reader.serial == "001514394512"
    assert reader.start_offset_ns == 336_277_000
    assert reader.depth_delay_ns == 0 and reader.subordinate_delay_ns == 0
    assert reader.wired_sync_mode == "STANDALONE"


def test_modes_and_tracks(reader):
    assert (reader.depth_mode, reader.color_mode, reader.ir_mode) == (
        "NFOV_UNBINNED", "MJPG_720P", "ACTIVE")
    tracks = {t["name"]: t for t in reader.tracks}
    assert list(tracks) == ["COLOR", "DEPTH", "IR", "IMU"]
    assert (tracks["COLOR"]["fourcc"], tracks["COLOR"]["width"], tracks["COLOR"]["height"]) == (
        "MJPG", 1280, 720)
    for name in ("DEPTH", "IR"):
        assert tracks[name]["codec"] == "V_MS/VFW/FOURCC"
        assert (tracks[name]["fourcc"], tracks[name]["width"], tracks[name]["height"]) == (
            "b16g", 640, 576)
        assert tracks[name]["frames"] == 1
    assert tracks["IMU"]["codec"] == "S_K4A/IMU"
    assert reader.duration_usec == 463945
    assert reader.warnings == []


def test_depth_frame_facts(reader):
    frames = reader.depth_frames()
    assert isinstance(frames, types.GeneratorType)  # streams, frame by frame
    (ts, depth), = list(frames)
    assert ts == 800222
    assert depth.dtype == np.uint16 and depth.shape == (576, 640)
    assert depth.min() == 0 and depth.max() == 3690
    assert int((depth == 0).sum()) == 86695


def test_ir_frame(reader):
    (ts, ir), = list(reader.ir_frames())
    assert ts == 800222
    assert ir.dtype == np.uint16 and ir.shape == (576, 640)
    assert ir.max() > 0


def test_color_packet_is_jpeg(reader):
    (ts, jpeg), = list(reader.color_packets())
    assert ts == 800222 and jpeg[:2] == b"\xff\xd8"


def test_imu_samples(reader):
    imu = reader.imu_samples()
    assert imu.shape == (1, 8) and imu.dtype == np.float64
    assert imu[0, 0] == 336_277_000
    assert np.linalg.norm(imu[0, 1:4]) == pytest.approx(9.87, abs=0.005)


def test_calibration_attachment(reader):
    assert json.loads(reader.calibration_json) == json.loads((DATA / "calibration.json").read_text())
    cal = reader.calibration
    assert (cal.depth_mode, cal.color_resolution) == ("NFOV_UNBINNED", "720P")
    np.testing.assert_allclose([cal.depth.fx, cal.depth.fy, cal.depth.cx, cal.depth.cy],
                               [504.6076, 504.7325, 332.7811, 348.8297], atol=1e-3)


def test_gravity_points_down_in_depth_frame(reader):
    g = reader.gravity_in_depth_frame()
    assert np.linalg.norm(g) == pytest.approx(1.0)
    # The camera was roughly level: gravity is mostly +y (down in the camera frame).
    assert g[1] > 0.95
    cal = reader.calibration
    acc = reader.imu_samples()[0, 1:4]
    np.testing.assert_allclose(g, -(cal.accel_to_depth[:3, :3] @ acc) / np.linalg.norm(acc))


def test_structure_of_real_recording():
    st = scan_structure(REC)
    assert st.timecode_scale_ns == 1000 and st.has_cues and st.cut_at is None
    by_name = {t.name: t for t in st.tracks.values()}
    assert by_name["DEPTH"].codec_private[:4] == (40).to_bytes(4, "little")
    assert by_name["DEPTH"].first_ts == 463945


@pytest.mark.parametrize("cut", [1_000_000, 1_300_000])
def test_truncated_mid_cluster(tmp_path, cut):
    bad = tmp_path / "cut.mkv"
    bad.write_bytes(REC.read_bytes()[:cut])
    with MkvReader(bad) as r:
        depth = list(r.depth_frames())
        ir = list(r.ir_frames())
        assert len(depth) == 1 and depth[0][0] == 800222  # the frame before the damage
        assert ir == []
        assert any("cut at byte" in w and "Cluster" in w for w in r.warnings)
        assert any("1 IR frame(s) lost" in w for w in r.warnings)
        assert r.lost_frames("DEPTH") == 0 and r.lost_frames("IR") == 1


def test_truncated_before_any_frame(tmp_path):
    bad = tmp_path / "head.mkv"
    bad.write_bytes(REC.read_bytes()[:3000])
    with pytest.raises(FormatError, match="head.mkv.*cut"):
        MkvReader(bad)


def test_not_an_mkv(tmp_path):
    bad = tmp_path / "fake.mkv"
    bad.write_bytes(b"RIFF....AVI LIST" + b"\x00" * 100)
    with pytest.raises(FormatError, match="fake.mkv.*not a Matroska"):
        MkvReader(bad)
    with pytest.raises(FormatError, match="missing.mkv.*not found"):
        MkvReader(tmp_path / "missing.mkv")
