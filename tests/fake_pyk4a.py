"""Fake native layers for the record tests: a scripted pyk4a, and the fake k4abt library build.

`make_pyk4a(rig)` returns a module with pyk4a 1.5's names and signatures (PyK4A, Config, the
IntEnums, connected_device_count, capture objects with .depth/.ir/.depth_timestamp_usec, sync jack
status, get_imu_sample, PyK4ARecord) whose devices follow `rig`: their serials, which sync jacks
have cables, how many captures they deliver, where they drop frames and when they fail. Like
the real hardware, a subordinate delivers nothing until a master with its colour camera running
has started, and a device that is not started raises. Every call that matters is logged in
`rig.events` so tests can check open/start order and configs.

Captures are deterministic: frame k of device d has depth[0, 0] = k % 4 (the fake tracker's body
count), depth[0, 1] = d, depth[0, 2] = k, the rest 1500 mm, IR = 100 + k.

`build_fake_k4abt(dir)` compiles tests/fake_k4abt.c with gcc into a shared library that stands in
for libk4abt and libk4a (None without gcc).
"""

from __future__ import annotations

import shutil
import subprocess
import types
from dataclasses import dataclass, field
from enum import IntEnum
from pathlib import Path

import numpy as np

HERE = Path(__file__).parent
CALIBRATION = (HERE / "data" / "calibration.json").read_text()
DEPTH_SHAPES = {1: (288, 320), 2: (576, 640), 3: (512, 512), 4: (1024, 1024)}
FPS_HZ = {0: 5, 1: 15, 2: 30}


class FPS(IntEnum):
    FPS_5 = 0
    FPS_15 = 1
    FPS_30 = 2


class ImageFormat(IntEnum):
    COLOR_MJPG = 0
    COLOR_NV12 = 1
    COLOR_YUY2 = 2
    COLOR_BGRA32 = 3
    DEPTH16 = 4
    IR16 = 5
    CUSTOM8 = 6
    CUSTOM16 = 7
    CUSTOM = 8


class DepthMode(IntEnum):
    OFF = 0
    NFOV_2X2BINNED = 1
    NFOV_UNBINNED = 2
    WFOV_2X2BINNED = 3
    WFOV_UNBINNED = 4
    PASSIVE_IR = 5


class ColorResolution(IntEnum):
    OFF = 0
    RES_720P = 1
    RES_1080P = 2
    RES_1440P = 3
    RES_1536P = 4
    RES_2160P = 5
    RES_3072P = 6


class WiredSyncMode(IntEnum):
    STANDALONE = 0
    MASTER = 1
    SUBORDINATE = 2


class K4AException(Exception):
    pass


class K4ATimeoutException(K4AException):
    pass


class Config:
    def __init__(self, color_resolution=ColorResolution.RES_720P, color_format=ImageFormat.COLOR_BGRA32,
                 depth_mode=DepthMode.NFOV_UNBINNED, camera_fps=FPS.FPS_30,
                 synchronized_images_only=True, depth_delay_off_color_usec=0,
                 wired_sync_mode=WiredSyncMode.STANDALONE, subordinate_delay_off_master_usec=0,
                 disable_streaming_indicator=False):
        self.color_resolution = color_resolution
        self.color_format = color_format
        self.depth_mode = depth_mode
        self.camera_fps = camera_fps
        self.synchronized_images_only = synchronized_images_only
        self.depth_delay_off_color_usec = depth_delay_off_color_usec
        self.wired_sync_mode = wired_sync_mode
        self.subordinate_delay_off_master_usec = subordinate_delay_off_master_usec
        self.disable_streaming_indicator = disable_streaming_indicator
        assert self.subordinate_delay_off_master_usec >= 0

    def unpack(self):
        return (self.color_format, self.color_resolution, self.depth_mode, self.camera_fps,
                self.synchronized_images_only, self.depth_delay_off_color_usec,
                self.wired_sync_mode, self.subordinate_delay_off_master_usec,
                self.disable_streaming_indicator)


@dataclass
class FakeDevice:
    serial: str
    sync_in: bool = False
    sync_out: bool = False
    frames: int = 10  # captures delivered; then get_capture times out
    fail_after: int | None = None  # K4AException (device unplugged) after this many captures
    drop: tuple[int, ...] = ()  # frame numbers the device skips
    start_usec: int = 1_000_000
    imu_per_frame: int = 2
    calibration: str = CALIBRATION


@dataclass
class Rig:
    devices: list[FakeDevice]
    events: list[tuple] = field(default_factory=list)
    record_fail_after: int | None = None  # PyK4ARecord.write_capture fails (disk full) after n


def make_pyk4a(rig: Rig) -> types.ModuleType:
    """A module that quacks like pyk4a, bound to `rig`."""
    started: dict[int, Config] = {}

    class PyK4ACapture:
        def __init__(self, depth, ir, ts):
            self._depth, self._ir, self._ts = depth, ir, ts
            self._capture_handle = object()  # not a PyCapsule: the tracker must copy arrays
            self.color = None

        @property
        def depth(self):
            return self._depth

        @property
        def ir(self):
            return self._ir

        @property
        def depth_timestamp_usec(self):
            return self._ts

        @property
        def ir_timestamp_usec(self):
            return self._ts

    class PyK4A:
        TIMEOUT_WAIT_INFINITE = -1

        def __init__(self, config=None, device_id=0, thread_safe=True):
            self._device_id = device_id
            self._config = config if config is not None else Config()
            self.thread_safe = thread_safe
            self._device_handle = None
            self.is_running = False
            self._k = 0  # next frame number
            self._delivered = 0
            self._imu_k = 0

        @property
        def _fake(self) -> FakeDevice:
            return rig.devices[self._device_id]

        @property
        def opened(self):
            return self._device_handle is not None

        def open(self):
            if self.opened:
                raise K4AException("Device already opened")
            if self._device_id >= len(rig.devices):
                raise K4AException(f"cannot open device {self._device_id}")
            self._device_handle = object()
            rig.events.append(("open", self._device_id))

        def close(self):
            if not self.opened:
                raise K4AException("Device is not opened")
            rig.events.append(("close", self._fake.serial))
            self._device_handle = None

        def start(self):
            if not self.opened:
                self.open()
            c = self._config
            rig.events.append(("start", self._fake.serial, WiredSyncMode(c.wired_sync_mode).name,
                               c.subordinate_delay_off_master_usec, ColorResolution(c.color_resolution).name))
            started[self._device_id] = c
            self.is_running = True

        def stop(self):
            rig.events.append(("stop", self._fake.serial))
            started.pop(self._device_id, None)
            self.is_running = False
            self.close()

        @property
        def serial(self):
            self._check()
            return self._fake.serial

        @property
        def calibration_raw(self):
            self._check()
            return self._fake.calibration

        @property
        def sync_jack_status(self):
            self._check()
            return self._fake.sync_in, self._fake.sync_out

        def _check(self):
            if not self.opened:
                raise K4AException("Device is not opened")

        def _synced(self) -> bool:
            """A subordinate sees frames only once a master with colour running has started."""
            if self._config.wired_sync_mode != WiredSyncMode.SUBORDINATE:
                return True
            return any(c.wired_sync_mode == WiredSyncMode.MASTER and c.color_resolution != ColorResolution.OFF
                       for c in started.values())

        def get_capture(self, timeout=TIMEOUT_WAIT_INFINITE):
            self._check()
            if not self.is_running:
                raise K4AException("cameras not started")
            fake = self._fake
            if fake.fail_after is not None and self._delivered >= fake.fail_after:
                raise K4AException("device disconnected")
            if self._delivered >= fake.frames or not self._synced():
                raise K4ATimeoutException()
            while self._k in fake.drop:
                self._k += 1
            k = self._k
            period = 1_000_000 // FPS_HZ[int(self._config.camera_fps)]
            ts = fake.start_usec + k * period + self._config.subordinate_delay_off_master_usec
            depth = None
            ir = None
            if self._config.depth_mode != DepthMode.OFF:
                depth = np.full(DEPTH_SHAPES[int(self._config.depth_mode)], 1500, np.uint16)
                depth[0, :3] = (k % 4, self._device_id, k)
                ir = np.full(depth.shape, 100 + k, np.uint16)
            self._k += 1
            self._delivered += 1
            return PyK4ACapture(depth, ir, ts)

        def get_imu_sample(self, timeout=TIMEOUT_WAIT_INFINITE):
            self._check()
            if self._imu_k >= self._delivered * self._fake.imu_per_frame:
                raise K4ATimeoutException()
            i = self._imu_k
            self._imu_k += 1
            t_usec = self._fake.start_usec + i * 625
            return {"temperature": 30.0, "acc_sample": (0.0, 0.0, -9.81), "acc_timestamp": t_usec,
                    "gyro_sample": (0.001, 0.0, 0.0), "gyro_timestamp": t_usec}

    class PyK4ARecord:
        def __init__(self, path, config, device=None, thread_safe=True):
            self._path = Path(path)
            self._config = config
            self._device = device
            self._writer = None
            self._header_written = False
            self._captures_count = 0

        @property
        def created(self):
            return self._writer is not None

        @property
        def header_written(self):
            return self._header_written

        @property
        def captures_count(self):
            return self._captures_count

        @property
        def path(self):
            return self._path

        def create(self):
            from kinfuse.io.mkv_writer import MkvWriter

            if self.created:
                raise K4AException(f"Record already created {self._path}")
            c, dev = self._config, self._device
            names = {1: "NFOV_2X2BINNED", 2: "NFOV_UNBINNED", 3: "WFOV_2X2BINNED", 4: "WFOV_UNBINNED"}
            self._writer = MkvWriter(
                self._path, dev.calibration_raw.encode(), dev.serial,
                depth_mode=names[int(c.depth_mode)], fps=FPS_HZ[int(c.camera_fps)], ir=True, imu=False,
                wired_sync_mode=WiredSyncMode(c.wired_sync_mode).name,
                subordinate_delay_ns=c.subordinate_delay_off_master_usec * 1000,
                start_offset_ns=dev._fake.start_usec * 1000)
            rig.events.append(("record_create", dev.serial, str(self._path)))

        def write_header(self):
            if self._header_written:
                raise K4AException(f"Header already written {self._path}")
            self._header_written = True

        def write_capture(self, capture):
            if not self.created:
                raise K4AException("Record not created.")
            if not self._header_written:
                self.write_header()
            if rig.record_fail_after is not None and self._captures_count >= rig.record_fail_after:
                raise K4AException(f"Cannot write capture {self._path}")
            self._writer.write_capture(capture.depth_timestamp_usec, capture.depth, capture.ir)
            self._captures_count += 1

        def flush(self):
            if not self.created:
                raise K4AException("Record not created.")

        def close(self):
            if not self.created:
                raise K4AException("Record not created.")
            self._writer.close()
            self._writer = None
            rig.events.append(("record_close", self._device.serial))

    module = types.ModuleType("pyk4a")
    module.__dict__.update(
        FPS=FPS, ImageFormat=ImageFormat, DepthMode=DepthMode, ColorResolution=ColorResolution,
        WiredSyncMode=WiredSyncMode, K4AException=K4AException, K4ATimeoutException=K4ATimeoutException,
        Config=Config, PyK4A=PyK4A, PyK4ACapture=PyK4ACapture, PyK4ARecord=PyK4ARecord,
        connected_device_count=lambda: len(rig.devices),
    )
    return module


def build_fake_k4abt(directory: Path) -> Path | None:
    """Compile tests/fake_k4abt.c into `directory`; None when no C compiler is installed."""
    cc = shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        return None
    out = Path(directory) / "libfake_k4abt.so"
    subprocess.run([cc, "-shared", "-fPIC", "-O1", "-o", str(out), str(HERE / "fake_k4abt.c")],
                   check=True, capture_output=True)
    return out
