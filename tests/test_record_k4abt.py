"""The k4abt ctypes binding against a fake libk4abt/libk4a compiled from tests/fake_k4abt.c."""

import ctypes

import numpy as np
import pytest
from fake_pyk4a import CALIBRATION, build_fake_k4abt

from kinfuse.errors import DependencyError, RecordError
from kinfuse.record import k4abt


@pytest.fixture(scope="module")
def fake_lib(tmp_path_factory):
    path = build_fake_k4abt(tmp_path_factory.mktemp("k4abt"))
    if path is None:
        pytest.skip("no C compiler to build the fake body tracking library")
    return path


@pytest.fixture
def sdk(fake_lib):
    sdk = k4abt.K4abtSdk(str(fake_lib), str(fake_lib))
    lib = ctypes.CDLL(str(fake_lib))
    lib.fake_set_paused(0)
    yield sdk
    assert lib.fake_live_objects() == 0, "trackers, captures or images leaked"


def frames_of(depth_shape=(576, 640), n=5, start_usec=5000):
    for k in range(n):
        depth = np.full(depth_shape, 1500, np.uint16)
        depth[0, :3] = (k % 4, 7, 40 + k)
        ir = np.full(depth_shape, 100 + k, np.uint16)
        yield depth, ir, start_usec + 33333 * k


def check_frame(frame, k):
    """The fake tracker's formula for capture k (see fake_k4abt.c)."""
    n = k % 4
    assert frame.n_bodies == n
    assert frame.positions_mm.shape == (n, 32, 3) and frame.quat_wxyz.shape == (n, 32, 4)
    np.testing.assert_array_equal(frame.ids, 100 + np.arange(n) + 7)
    i, j = np.meshgrid(np.arange(n), np.arange(32), indexing="ij")
    np.testing.assert_array_equal(frame.positions_mm[..., 0], 1000 * i + j)
    np.testing.assert_array_equal(frame.positions_mm[..., 1], 40 + k)
    np.testing.assert_array_equal(frame.positions_mm[..., 2], 100 + k)
    np.testing.assert_array_equal(frame.quat_wxyz[..., 0], 1.0)
    np.testing.assert_array_equal(frame.quat_wxyz[..., 1], i)
    np.testing.assert_array_equal(frame.quat_wxyz[..., 2], j)
    np.testing.assert_array_equal(frame.quat_wxyz[..., 3], 0.5)
    np.testing.assert_array_equal(frame.confidence, (i + j) % 4)
    assert frame.confidence.dtype == np.uint8


def test_struct_sizes_match_the_sdk_headers():
    assert ctypes.sizeof(k4abt.K4aCalibration) == 1032
    assert k4abt.JOINT_DTYPE.itemsize == 32 and k4abt.SKELETON_BYTES == 1024
    # three int32 then a pointer aligned to its size
    assert ctypes.sizeof(k4abt.TrackerConfiguration) == (24 if ctypes.sizeof(ctypes.c_void_p) == 8 else 16)


def test_missing_library_says_what_to_install(monkeypatch, tmp_path):
    monkeypatch.setenv("KINFUSE_K4ABT_LIB", str(tmp_path / "nope.so"))
    with pytest.raises(DependencyError, match="Body Tracking SDK"):
        k4abt.K4abtSdk()
    sdk, why = k4abt.sdk_or_reason()
    assert sdk is None and "install" in why


def test_calibration_from_raw_json(sdk):
    calib = sdk.calibration(CALIBRATION, "NFOV_UNBINNED")
    assert calib.depth_mode == 2
    assert (calib.depth_camera_calibration.resolution_width,
            calib.depth_camera_calibration.resolution_height) == (640, 576)
    assert calib.depth_camera_calibration.metric_radius == pytest.approx(1.7)
    with pytest.raises(RecordError, match="rejected"):
        sdk.calibration(b"{}", "NFOV_UNBINNED")
    with pytest.raises(RecordError, match="depth mode"):
        sdk.calibration(CALIBRATION, "OFF")


def test_tracker_config_is_passed_by_value(sdk, fake_lib):
    lib = ctypes.CDLL(str(fake_lib))
    with sdk.tracker(CALIBRATION, "NFOV_2X2BINNED", processing_mode="cpu", orientation="flip180",
                     gpu_device_id=3, model_path="/models/lite.onnx") as tracker:
        assert (tracker.width, tracker.height) == (320, 288)
    o, m, g = ctypes.c_int(), ctypes.c_int(), ctypes.c_int()
    model = ctypes.create_string_buffer(256)
    lib.fake_last_config(ctypes.byref(o), ctypes.byref(m), ctypes.byref(g), model, 256)
    assert (o.value, m.value, g.value, model.value) == (3, 1, 3, b"/models/lite.onnx")
    with pytest.raises(RecordError, match="processing mode"):
        sdk.tracker(CALIBRATION, "NFOV_2X2BINNED", processing_mode="quantum")


def test_submit_returns_every_frame_in_order(sdk):
    got = []
    with sdk.tracker(CALIBRATION, "NFOV_UNBINNED") as tracker:
        for depth, ir, ts in frames_of(n=6):
            got += tracker.submit(depth, ir, ts)
        got += list(tracker.finish())
    assert [f.timestamp_usec for f in got] == [5000 + 33333 * k for k in range(6)]
    assert [f.frame_id for f in got] == list(range(6))
    for k, frame in enumerate(got):
        check_frame(frame, k)


def test_full_queue_blocks_offline_and_skips_live(sdk, fake_lib):
    lib = ctypes.CDLL(str(fake_lib))
    lib.fake_set_paused(1)  # results wait, as if the GPU were busy
    frames = list(frames_of(n=4))
    with sdk.tracker(CALIBRATION, "NFOV_UNBINNED") as tracker:
        assert tracker.submit(*frames[0]) == [] and tracker.submit(*frames[1]) == []
        assert tracker.submit(*frames[2], block=False) == []  # queue full: live capture skips
        assert tracker.skipped == 1
        ready = tracker.submit(*frames[3], block=True)  # offline waits for a result to make room
        assert [f.timestamp_usec for f in ready] == [frames[0][2]]
        rest = list(tracker.finish())
    assert [f.timestamp_usec for f in rest] == [frames[1][2], frames[3][2]]
    check_frame(rest[1], 3)


def test_wrong_image_size_or_missing_ir(sdk):
    with sdk.tracker(CALIBRATION, "NFOV_UNBINNED") as tracker:
        with pytest.raises(RecordError, match="needs 640x576"):
            tracker.submit(np.zeros((288, 320), np.uint16), np.zeros((288, 320), np.uint16), 0)
        with pytest.raises(RecordError, match="IR"):
            tracker.submit(np.zeros((576, 640), np.uint16), None, 0)


def test_native_capture_handle_from_a_pyk4a_style_capsule(sdk):
    """pyk4a keeps a pointer to its k4a_capture_t in a PyCapsule; the tracker can take it as is."""
    depth, ir, ts = next(frames_of(n=2, start_usec=777))
    depth[0, 0] = 3
    with sdk.tracker(CALIBRATION, "NFOV_UNBINNED") as tracker:
        handle = tracker._capture_from_arrays(depth, ir, ts)
        slot = ctypes.c_void_p(handle)
        new = ctypes.pythonapi.PyCapsule_New
        new.restype, new.argtypes = ctypes.py_object, [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_void_p]
        name = b"pyk4a capture handle"
        capsule = new(ctypes.addressof(slot), name, None)
        pointer = k4abt.capsule_pointer(capsule, name)
        assert ctypes.c_void_p.from_address(pointer).value == handle
        frames = tracker.submit_handle(ctypes.c_void_p.from_address(pointer).value)
        sdk.capture_release(handle)
        frames += list(tracker.finish())
        with pytest.raises(TypeError):
            k4abt.capsule_pointer(object(), name)
    assert len(frames) == 1 and frames[0].timestamp_usec == 777 and frames[0].n_bodies == 3
