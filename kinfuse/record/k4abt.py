"""ctypes binding to the Azure Kinect Body Tracking SDK (k4abt), loaded at run time.

No compile step: `load_sdk()` opens libk4abt (k4abt.dll on Windows) and libk4a (k4a.dll), which
the body tracking SDK always sits next to, and declares the few functions kinfuse needs. A
`BodyTracker` turns depth + IR images (numpy arrays, or a native k4a_capture_t from pyk4a) into
BodyFrames with the SDK's 32 joints, millimetre positions in the depth camera frame, w-x-y-z
quaternions and confidence levels.

Library search order: the environment variables KINFUSE_K4ABT_LIB / KINFUSE_K4A_LIB (a full
path), then the versioned and plain names through the system loader, then the SDK's default
install folders on Windows. Without the SDK, `load_sdk` raises a DependencyError that says what
to install.

Struct layouts follow k4abttypes.h / k4atypes.h of Body Tracking SDK 1.1 and Sensor SDK 1.4:
k4abt_joint_t is {k4a_float3_t position (mm), k4a_quaternion_t orientation (w, x, y, z),
int32 confidence_level} = 32 bytes, k4abt_skeleton_t is 32 of those, k4a_calibration_t is 1032
bytes and k4abt_tracker_configuration_t is {int32 sensor_orientation, int32 processing_mode,
int32 gpu_device_id, const char *model_path} passed by value.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from kinfuse.errors import DependencyError, RecordError
from kinfuse.skeleton import K4ABT32, BodyFrame

K4A_RESULT_SUCCEEDED = 0
K4A_WAIT_SUCCEEDED, K4A_WAIT_FAILED, K4A_WAIT_TIMEOUT = 0, 1, 2
K4A_WAIT_INFINITE = -1
K4A_IMAGE_FORMAT_DEPTH16, K4A_IMAGE_FORMAT_IR16 = 4, 5
K4ABT_JOINT_COUNT = 32

DEPTH_MODES = {"NFOV_2X2BINNED": 1, "NFOV_UNBINNED": 2, "WFOV_2X2BINNED": 3, "WFOV_UNBINNED": 4}
PROCESSING_MODES = {"gpu": 0, "cpu": 1, "cuda": 2, "tensorrt": 3, "directml": 4}
ORIENTATIONS = {"default": 0, "clockwise90": 1, "counterclockwise90": 2, "flip180": 3}

# One k4abt_joint_t; a skeleton is (32,) of these, so a frame's bodies read as one (N, 32) array.
JOINT_DTYPE = np.dtype([("position", "<f4", 3), ("orientation", "<f4", 4), ("confidence", "<i4")])
SKELETON_BYTES = JOINT_DTYPE.itemsize * K4ABT_JOINT_COUNT  # 1024

INSTALL_HINT = (
    "install the Azure Kinect Body Tracking SDK 1.1 (Linux: the libk4abt1.1 package from "
    "Microsoft's package repository, next to libk4a1.4; Windows: the Body Tracking SDK installer) "
    "or point KINFUSE_K4ABT_LIB at libk4abt.so / k4abt.dll"
)


class _Extrinsics(ctypes.Structure):
    _fields_ = [("rotation", ctypes.c_float * 9), ("translation", ctypes.c_float * 3)]


class _Intrinsics(ctypes.Structure):
    _fields_ = [("type", ctypes.c_int32), ("parameter_count", ctypes.c_uint32),
                ("parameters", ctypes.c_float * 15)]


class _CameraCalibration(ctypes.Structure):
    _fields_ = [("extrinsics", _Extrinsics), ("intrinsics", _Intrinsics),
                ("resolution_width", ctypes.c_int32), ("resolution_height", ctypes.c_int32),
                ("metric_radius", ctypes.c_float)]


class K4aCalibration(ctypes.Structure):
    """k4a_calibration_t (only filled by the SDK; kinfuse reads the depth resolution)."""

    _fields_ = [("depth_camera_calibration", _CameraCalibration),
                ("color_camera_calibration", _CameraCalibration),
                ("extrinsics", (_Extrinsics * 4) * 4),
                ("depth_mode", ctypes.c_int32), ("color_resolution", ctypes.c_int32)]


class TrackerConfiguration(ctypes.Structure):
    _fields_ = [("sensor_orientation", ctypes.c_int32), ("processing_mode", ctypes.c_int32),
                ("gpu_device_id", ctypes.c_int32), ("model_path", ctypes.c_char_p)]


_LIB_NAMES = {
    "k4abt": {"win32": ["k4abt.dll"], "default": ["libk4abt.so.1.1", "libk4abt.so.1.0", "libk4abt.so"]},
    "k4a": {"win32": ["k4a.dll"], "default": ["libk4a.so.1.4", "libk4a.so.1.3", "libk4a.so"]},
}
_WINDOWS_DIRS = [
    r"C:\Program Files\Azure Kinect Body Tracking SDK\sdk\windows-desktop\amd64\release\bin",
    r"C:\Program Files\Azure Kinect Body Tracking SDK\tools",
    r"C:\Program Files\Azure Kinect SDK v1.4.1\sdk\windows-desktop\amd64\release\bin",
]


def _open_library(kind: str, path: str | None) -> ctypes.CDLL:
    """Open one SDK library; `path` (or the env override) wins over the search."""
    path = path or os.environ.get(f"KINFUSE_{kind.upper()}_LIB")
    if path:
        try:
            return ctypes.CDLL(str(path))
        except OSError as e:
            raise DependencyError(f"cannot load {path} ({e}); {INSTALL_HINT}") from None
    names = _LIB_NAMES[kind]["win32" if sys.platform == "win32" else "default"]
    found = ctypes.util.find_library(kind)
    candidates = names + ([found] if found else [])
    if sys.platform == "win32":
        candidates += [str(Path(d) / names[0]) for d in _WINDOWS_DIRS if Path(d).is_dir()]
    for name in candidates:
        try:
            return ctypes.CDLL(name)
        except OSError:
            continue
    raise DependencyError(f"the body tracking SDK library {names[-1]} was not found; {INSTALL_HINT}")


def _declare(lib: ctypes.CDLL, name: str, restype, *argtypes):
    try:
        fn = getattr(lib, name)
    except AttributeError:
        raise DependencyError(f"{lib._name} has no {name}: an incompatible SDK version; {INSTALL_HINT}") from None
    fn.restype, fn.argtypes = restype, list(argtypes)
    return fn


class K4abtSdk:
    """The loaded libraries with typed function pointers. Use `load_sdk()`."""

    def __init__(self, k4abt_path: str | None = None, k4a_path: str | None = None):
        bt = _open_library("k4abt", k4abt_path)
        k4a = _open_library("k4a", k4a_path)
        vp, i32, u32, u64 = ctypes.c_void_p, ctypes.c_int32, ctypes.c_uint32, ctypes.c_uint64
        pvp = ctypes.POINTER(vp)
        self.paths = (bt._name, k4a._name)
        self.tracker_create = _declare(bt, "k4abt_tracker_create", i32, ctypes.POINTER(K4aCalibration),
                                       TrackerConfiguration, pvp)
        self.tracker_destroy = _declare(bt, "k4abt_tracker_destroy", None, vp)
        self.tracker_shutdown = _declare(bt, "k4abt_tracker_shutdown", None, vp)
        self.tracker_enqueue_capture = _declare(bt, "k4abt_tracker_enqueue_capture", i32, vp, vp, i32)
        self.tracker_pop_result = _declare(bt, "k4abt_tracker_pop_result", i32, vp, pvp, i32)
        self.frame_release = _declare(bt, "k4abt_frame_release", None, vp)
        self.frame_get_num_bodies = _declare(bt, "k4abt_frame_get_num_bodies", u32, vp)
        self.frame_get_body_skeleton = _declare(bt, "k4abt_frame_get_body_skeleton", i32, vp, u32, vp)
        self.frame_get_body_id = _declare(bt, "k4abt_frame_get_body_id", u32, vp, u32)
        self.frame_get_device_timestamp_usec = _declare(bt, "k4abt_frame_get_device_timestamp_usec", u64, vp)
        self.calibration_get_from_raw = _declare(k4a, "k4a_calibration_get_from_raw", i32, ctypes.c_char_p,
                                                 ctypes.c_size_t, i32, i32, ctypes.POINTER(K4aCalibration))
        self.capture_create = _declare(k4a, "k4a_capture_create", i32, pvp)
        self.capture_release = _declare(k4a, "k4a_capture_release", None, vp)
        self.capture_set_depth_image = _declare(k4a, "k4a_capture_set_depth_image", None, vp, vp)
        self.capture_set_ir_image = _declare(k4a, "k4a_capture_set_ir_image", None, vp, vp)
        self.image_create = _declare(k4a, "k4a_image_create", i32, i32, i32, i32, i32, pvp)
        self.image_get_buffer = _declare(k4a, "k4a_image_get_buffer", ctypes.POINTER(ctypes.c_uint8), vp)
        self.image_release = _declare(k4a, "k4a_image_release", None, vp)
        try:  # Sensor SDK >= 1.2; 1.1 only has the older name
            self.image_set_timestamp = _declare(k4a, "k4a_image_set_device_timestamp_usec", None, vp, u64)
        except DependencyError:
            self.image_set_timestamp = _declare(k4a, "k4a_image_set_timestamp_usec", None, vp, u64)

    def calibration(self, calibration_json: bytes | str, depth_mode: str) -> K4aCalibration:
        """k4a_calibration_t from a device's raw calibration JSON for one depth mode."""
        raw = calibration_json.encode() if isinstance(calibration_json, str) else bytes(calibration_json)
        if depth_mode not in DEPTH_MODES:
            raise RecordError(f"body tracking needs a depth mode, got {depth_mode!r}")
        raw = raw.rstrip(b"\0") + b"\0"  # the SDK wants the terminating NUL counted
        calib = K4aCalibration()
        res = self.calibration_get_from_raw(raw, len(raw), DEPTH_MODES[depth_mode], 0, ctypes.byref(calib))
        if res != K4A_RESULT_SUCCEEDED:
            raise RecordError("the k4a SDK rejected the device calibration (k4a_calibration_get_from_raw)")
        return calib

    def tracker(self, calibration_json: bytes | str, depth_mode: str, processing_mode: str = "gpu",
                orientation: str = "default", gpu_device_id: int = 0,
                model_path: str | None = None) -> BodyTracker:
        return BodyTracker(self, self.calibration(calibration_json, depth_mode), processing_mode,
                           orientation, gpu_device_id, model_path)


_SDK: dict[tuple, K4abtSdk] = {}


def load_sdk(k4abt_path: str | None = None, k4a_path: str | None = None) -> K4abtSdk:
    """The body tracking SDK, loaded once per process; DependencyError when not installed."""
    key = (k4abt_path, k4a_path, os.environ.get("KINFUSE_K4ABT_LIB"), os.environ.get("KINFUSE_K4A_LIB"))
    if key not in _SDK:
        _SDK[key] = K4abtSdk(k4abt_path, k4a_path)
    return _SDK[key]


def sdk_or_reason(k4abt_path: str | None = None, k4a_path: str | None = None) -> tuple[K4abtSdk | None, str]:
    """(sdk, "") when the SDK loads, else (None, why): for backends that track only when they can."""
    try:
        return load_sdk(k4abt_path, k4a_path), ""
    except DependencyError as e:
        return None, str(e)


def capsule_pointer(capsule, name: bytes) -> int:
    """The pointer a PyCapsule holds (pyk4a keeps its k4a handles in capsules)."""
    get = ctypes.pythonapi.PyCapsule_GetPointer
    get.restype, get.argtypes = ctypes.c_void_p, [ctypes.py_object, ctypes.c_char_p]
    is_valid = ctypes.pythonapi.PyCapsule_IsValid
    is_valid.restype, is_valid.argtypes = ctypes.c_int, [ctypes.py_object, ctypes.c_char_p]
    if not is_valid(capsule, name):
        raise TypeError(f"not a PyCapsule named {name.decode()}")
    return get(capsule, name)


class BodyTracker:
    """One k4abt tracker (one per device); a context manager.

    `submit` enqueues a capture and returns the body frames that are ready (the SDK works
    asynchronously, so a result usually belongs to an earlier capture and carries its device
    timestamp). `finish` shuts the tracker down and returns what is still queued.
    """

    def __init__(self, sdk: K4abtSdk, calibration: K4aCalibration, processing_mode: str = "gpu",
                 orientation: str = "default", gpu_device_id: int = 0, model_path: str | None = None):
        if processing_mode not in PROCESSING_MODES:
            raise RecordError(f"unknown body tracking processing mode {processing_mode!r} "
                              f"(known: {', '.join(PROCESSING_MODES)})")
        self.sdk = sdk
        self.calibration = calibration
        self.width = calibration.depth_camera_calibration.resolution_width
        self.height = calibration.depth_camera_calibration.resolution_height
        self._model_path = model_path.encode() if model_path else None  # kept alive for the SDK
        config = TrackerConfiguration(ORIENTATIONS[orientation], PROCESSING_MODES[processing_mode],
                                      gpu_device_id, self._model_path)
        handle = ctypes.c_void_p()
        if sdk.tracker_create(ctypes.byref(calibration), config, ctypes.byref(handle)) != K4A_RESULT_SUCCEEDED:
            raise RecordError(f"k4abt_tracker_create failed (processing mode {processing_mode}; the GPU "
                              "modes need CUDA/cuDNN or DirectML, try processing mode cpu)")
        self.handle = handle
        self.frames_out = 0
        self.skipped = 0  # captures not tracked because the queue was full (non-blocking submit)
        self._shut = False

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _capture_from_arrays(self, depth: np.ndarray, ir: np.ndarray | None, timestamp_usec: int) -> int:
        sdk = self.sdk
        if depth.shape != (self.height, self.width):
            raise RecordError(f"depth image is {depth.shape[1]}x{depth.shape[0]}, the tracker's depth mode "
                              f"needs {self.width}x{self.height}")
        if ir is None:
            raise RecordError("body tracking needs the IR image with each depth image")
        capture = ctypes.c_void_p()
        if sdk.capture_create(ctypes.byref(capture)) != K4A_RESULT_SUCCEEDED:
            raise RecordError("k4a_capture_create failed")
        try:
            for fmt, pixels, attach in ((K4A_IMAGE_FORMAT_DEPTH16, depth, sdk.capture_set_depth_image),
                                        (K4A_IMAGE_FORMAT_IR16, ir, sdk.capture_set_ir_image)):
                pixels = np.ascontiguousarray(pixels, dtype="<u2")
                h, w = pixels.shape
                image = ctypes.c_void_p()
                if sdk.image_create(fmt, w, h, w * 2, ctypes.byref(image)) != K4A_RESULT_SUCCEEDED:
                    raise RecordError("k4a_image_create failed")
                ctypes.memmove(sdk.image_get_buffer(image), pixels.ctypes.data, pixels.nbytes)
                sdk.image_set_timestamp(image, int(timestamp_usec))
                attach(capture, image)  # the capture holds its own reference
                sdk.image_release(image)
        except BaseException:
            sdk.capture_release(capture)
            raise
        return capture.value

    def submit(self, depth: np.ndarray, ir: np.ndarray | None, timestamp_usec: int,
               block: bool = True) -> list[BodyFrame]:
        """Track one depth + IR pair; return the frames ready now (possibly none)."""
        capture = self._capture_from_arrays(depth, ir, timestamp_usec)
        try:
            return self.submit_handle(capture, block)
        finally:
            self.sdk.capture_release(capture)

    def submit_handle(self, capture_handle: int, block: bool = True) -> list[BodyFrame]:
        """Track a native k4a_capture_t (the caller keeps and releases its reference).

        When the SDK's queue is full: with `block`, wait for one result to make room (offline
        playback loses nothing); without, count the capture in `skipped` (live capture must not
        stall the device queues).
        """
        ready = []
        while True:
            res = self.sdk.tracker_enqueue_capture(self.handle, capture_handle, 0)
            if res == K4A_WAIT_SUCCEEDED:
                break
            if res == K4A_WAIT_FAILED:
                raise RecordError("k4abt_tracker_enqueue_capture failed (a capture without depth, or "
                                  "the tracker was shut down)")
            if not block:
                self.skipped += 1
                break
            frame = self.pop(K4A_WAIT_INFINITE)
            if frame is None:
                raise RecordError("the body tracker's queue is full and it returns no results")
            ready.append(frame)
        while (frame := self.pop(0)) is not None:
            ready.append(frame)
        return ready

    def pop(self, timeout_ms: int = 0) -> BodyFrame | None:
        """The next body frame, or None when none is ready within the timeout (or after shutdown)."""
        sdk = self.sdk
        frame = ctypes.c_void_p()
        res = sdk.tracker_pop_result(self.handle, ctypes.byref(frame), int(timeout_ms))
        if res != K4A_WAIT_SUCCEEDED:
            if res == K4A_WAIT_FAILED and not self._shut:
                raise RecordError("k4abt_tracker_pop_result failed")
            return None
        try:
            n = sdk.frame_get_num_bodies(frame)
            skeletons = np.zeros((n, K4ABT_JOINT_COUNT), JOINT_DTYPE)
            ids = np.zeros(n, np.int64)
            base = skeletons.ctypes.data
            for i in range(n):  # one call per body, the joints arrive as a block
                if sdk.frame_get_body_skeleton(frame, i, base + i * SKELETON_BYTES) != K4A_RESULT_SUCCEEDED:
                    raise RecordError(f"k4abt_frame_get_body_skeleton failed for body {i}")
                ids[i] = sdk.frame_get_body_id(frame, i)
            timestamp_usec = int(sdk.frame_get_device_timestamp_usec(frame))
        finally:
            sdk.frame_release(frame)
        body_frame = BodyFrame(
            timestamp_usec, self.frames_out, ids,
            skeletons["position"].astype(np.float64),
            skeletons["orientation"].astype(np.float64),
            np.clip(skeletons["confidence"], 0, 3).astype(np.uint8),
        )
        self.frames_out += 1
        return body_frame

    def finish(self) -> Iterator[BodyFrame]:
        """Shut the tracker down and yield every result still queued."""
        if self.handle is None:
            return
        if not self._shut:
            self.sdk.tracker_shutdown(self.handle)
            self._shut = True
        while (frame := self.pop(K4A_WAIT_INFINITE)) is not None:
            yield frame

    def close(self) -> None:
        if self.handle is not None:
            if not self._shut:
                self.sdk.tracker_shutdown(self.handle)
                self._shut = True
            self.sdk.tracker_destroy(self.handle)
            self.handle = None


__all__ = ["BodyTracker", "K4abtSdk", "K4aCalibration", "JOINT_DTYPE", "capsule_pointer",
           "load_sdk", "sdk_or_reason", "K4ABT32"]
