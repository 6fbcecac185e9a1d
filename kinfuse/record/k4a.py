"""Live capture from Azure Kinect devices through pyk4a (the only module that imports it).

`K4aBackend` opens all connected devices (or the indices given), works out the wired sync set-up
from the sync jacks, starts the subordinates before the master and yields every device's
captures, with body tracking through kinfuse.record.k4abt when the Body Tracking SDK is
installed (without it: depth/colour only, said in `notes`).

Wired sync (`sync="auto"`): the device with a cable in SYNC OUT and none in SYNC IN is the
master; every device with SYNC IN connected is a subordinate, the k-th one (by device index)
delayed by k x 160 us (`subordinate_delay_off_master_usec`) so that the depth lasers do not
interfere. A device with no cable while others are chained, no master, or two candidate masters
are errors that say which cable to plug. The master must run its colour camera (it drives the
sync pulses), so colour is switched on for it when colour is off (720p MJPEG, noted). A single
device records standalone. `sync="off"` records every device standalone; `master=INDEX` names the
master and makes the others subordinates without reading the jacks (for hardware whose jack
detection is not reported, e.g. an Orbbec sync hub).

MKV files: with colour on, through pyk4a's recorder (the SDK's own k4arecorder layout with the
colour track; pyk4a cannot add the IMU track). With colour off, through kinfuse's MkvWriter
(depth, IR and IMU, same layout). `recorder="sdk" | "kinfuse"` forces one.

Orbbec Femto Bolt / Mega: install Orbbec's K4A wrapper (OrbbecSDK-K4A-Wrapper releases: a
libk4a.so / k4a.dll with the Azure Kinect Sensor SDK 1.4 API on top of OrbbecSDK), make it the
libk4a that pyk4a loads (Linux: put its lib folder first in LD_LIBRARY_PATH, or build pyk4a
against its include/ and lib/ folders; Windows: put its bin folder on PATH / next to
python.exe), and keep the wrapper's OrbbecSDKConfig xml next to it. Everything here then works
unchanged: the Femto reports the same depth modes (NFOV/WFOV), calibration JSON and sync roles,
and the Body Tracking SDK runs on its captures. Sync goes through Orbbec's sync hub or the 8-pin
cable; if the wrapper reports no jack status on your firmware, pass `master=INDEX`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kinfuse.errors import DependencyError, RecordError, UsageError
from kinfuse.record.backend import Backend, Capture, SensorSpec

DEPTH_MODES = ("NFOV_2X2BINNED", "NFOV_UNBINNED", "WFOV_2X2BINNED", "WFOV_UNBINNED", "PASSIVE_IR", "OFF")
COLOR_RESOLUTIONS = ("OFF", "720P", "1080P", "1440P", "1536P", "2160P", "3072P")
COLOR_FORMATS = ("MJPG", "BGRA32", "NV12", "YUY2")
FPS_VALUES = (5, 15, 30)
SYNC_STEP_USEC = 160
CAPTURE_CAPSULE = b"pyk4a capture handle"


@dataclass
class DeviceInfo:
    """What a probe of one device found: index, serial and which sync jacks have a cable."""

    index: int
    serial: str
    sync_in: bool
    sync_out: bool


@dataclass
class SyncRole:
    index: int
    serial: str
    mode: str  # MASTER | SUBORDINATE | STANDALONE
    delay_usec: int = 0


def plan_sync(devices: list[DeviceInfo], sync: str = "auto", master: int | None = None,
              delay_step_usec: int = SYNC_STEP_USEC) -> list[SyncRole]:
    """Sync roles in start-up reading order: the master first, then the subordinates by delay.

    Raises RecordError naming the cable to plug when the jacks do not form one chain.
    """
    if delay_step_usec < SYNC_STEP_USEC or delay_step_usec % SYNC_STEP_USEC:
        raise UsageError(f"the subordinate delay step must be a multiple of {SYNC_STEP_USEC} us, "
                         f"got {delay_step_usec}")
    by_index = sorted(devices, key=lambda d: d.index)
    if sync == "off" or (len(by_index) == 1 and master is None):
        return [SyncRole(d.index, d.serial, "STANDALONE") for d in by_index]
    if sync != "auto":
        raise UsageError(f"sync must be auto or off, got {sync!r}")
    if master is not None:
        if master not in {d.index for d in by_index}:
            raise UsageError(f"master device {master} is not among the devices recorded "
                             f"({', '.join(str(d.index) for d in by_index)})")
        chain = [d for d in by_index if d.index == master] + [d for d in by_index if d.index != master]
    else:
        def name(d):
            return f"device {d.index} ({d.serial})"

        if not any(d.sync_in or d.sync_out for d in by_index):
            raise RecordError(f"{len(by_index)} devices but no sync cables: connect the master's SYNC "
                              "OUT to the next device's SYNC IN (and so on, a daisy chain), or record "
                              "unsynchronised with --no-sync")
        loose = [d for d in by_index if not (d.sync_in or d.sync_out)]
        if loose:
            raise RecordError(f"{', '.join(map(name, loose))}: no sync cable connected; connect its "
                              "SYNC IN to the SYNC OUT of the previous device in the chain")
        masters = [d for d in by_index if d.sync_out and not d.sync_in]
        if not masters:
            raise RecordError("every device has a cable in SYNC IN, so none can be the master: the "
                              "master is the device with only its SYNC OUT connected")
        if len(masters) > 1:
            raise RecordError(f"{' and '.join(map(name, masters))} both have only SYNC OUT connected; "
                              "one chain needs exactly one master, connect the others' SYNC IN")
        chain = masters + [d for d in by_index if d.sync_in]
    roles = [SyncRole(chain[0].index, chain[0].serial, "MASTER")]
    roles += [SyncRole(d.index, d.serial, "SUBORDINATE", k * delay_step_usec)
              for k, d in enumerate(chain[1:], start=1)]
    return roles


def import_pyk4a():
    try:
        import pyk4a
    except ImportError as e:
        raise DependencyError(
            f"live capture needs pyk4a and the Azure Kinect Sensor SDK ({e}): install the SDK "
            "(libk4a1.4 + libk4a1.4-dev on Linux, the Sensor SDK installer on Windows), then "
            "pyk4a (kinfuse's kinect extra: pip install pyk4a)") from None
    return pyk4a


class K4aBackend(Backend):
    """All connected Azure Kinect devices (or `devices`, a list of indices), live."""

    name = "k4a"

    def __init__(self, devices: list[int] | None = None, depth_mode: str = "NFOV_UNBINNED",
                 color_resolution: str = "OFF", color_format: str = "MJPG", fps: int = 30,
                 sync: str = "auto", master: int | None = None,
                 sync_delay_step_usec: int = SYNC_STEP_USEC, body_tracking: bool = True,
                 processing_mode: str = "gpu", recorder: str = "auto", timeout_ms: int = 1000,
                 pyk4a_module=None, k4abt_sdk=None):
        depth_mode, color_resolution = depth_mode.upper(), color_resolution.upper()
        color_format = color_format.upper()
        if depth_mode not in DEPTH_MODES:
            raise UsageError(f"depth mode {depth_mode!r}: one of {', '.join(DEPTH_MODES)}")
        if color_resolution.removeprefix("RES_") not in COLOR_RESOLUTIONS:
            raise UsageError(f"colour resolution {color_resolution!r}: one of {', '.join(COLOR_RESOLUTIONS)}")
        color_resolution = color_resolution.removeprefix("RES_")
        if color_format not in COLOR_FORMATS:
            raise UsageError(f"colour format {color_format!r}: one of {', '.join(COLOR_FORMATS)}")
        if fps not in FPS_VALUES:
            raise UsageError(f"fps {fps}: the Azure Kinect runs at 5, 15 or 30")
        if fps == 30 and (depth_mode == "WFOV_UNBINNED" or color_resolution == "3072P"):
            raise UsageError(f"{depth_mode if depth_mode == 'WFOV_UNBINNED' else '3072P colour'} runs "
                             "at most at 15 fps")
        if color_format in ("NV12", "YUY2") and color_resolution not in ("OFF", "720P"):
            raise UsageError(f"colour format {color_format} exists only at 720P")
        if depth_mode == "OFF" and color_resolution == "OFF":
            raise UsageError("both depth and colour are off: nothing to record")
        if recorder not in ("auto", "sdk", "kinfuse"):
            raise UsageError(f"recorder must be auto, sdk or kinfuse, got {recorder!r}")
        if devices is not None and len(set(devices)) != len(devices):
            raise UsageError(f"--devices lists a device twice: {devices}")
        self.device_indices = devices
        self.depth_mode, self.color_resolution, self.color_format = depth_mode, color_resolution, color_format
        self.fps = fps
        self.sync, self.master, self.sync_step = sync, master, sync_delay_step_usec
        self.want_tracking = body_tracking and depth_mode not in ("OFF", "PASSIVE_IR")
        self.processing_mode = processing_mode
        self.timeout_ms = timeout_ms
        self._pk = pyk4a_module
        self._sdk = k4abt_sdk
        self.recorder = recorder if recorder != "auto" else ("sdk" if color_resolution != "OFF" else "kinfuse")
        self.records_mkv = self.recorder == "sdk"
        self.sensors: list[SensorSpec] = []
        self.notes: list[str] = []
        self.roles: list[SyncRole] = []
        self._devices: dict[str, object] = {}  # sensor id -> PyK4A, in reading order
        self._configs: dict[str, object] = {}
        self._records: dict[str, object] = {}
        self._trackers: dict[str, object] = {}
        self._started: list[str] = []

    # -- set-up --------------------------------------------------------------------------------

    def _k4a_call(self, what: str, fn, *args):
        pk = self._pk
        try:
            return fn(*args)
        except pk.K4ATimeoutException:
            raise RecordError(f"{what}: timed out") from None
        except pk.K4AException as e:
            raise RecordError(f"{what} failed ({e or 'K4A error'})") from None

    def open(self) -> None:
        pk = self._pk = self._pk or import_pyk4a()
        count = pk.connected_device_count()
        if count == 0:
            raise RecordError("no Azure Kinect connected (check USB and power; Orbbec Femto devices "
                              "need Orbbec's K4A wrapper, see kinfuse.record.k4a)")
        indices = self.device_indices if self.device_indices is not None else list(range(count))
        wrong = [i for i in indices if not 0 <= i < count]
        if wrong:
            raise UsageError(f"--devices {','.join(map(str, wrong))}: {count} device(s) connected "
                             f"(indices 0..{count - 1})")
        infos = [self._probe(i) for i in indices]
        self.roles = plan_sync(infos, self.sync, self.master, self.sync_step)
        if len(infos) == 1 and any(d.sync_in or d.sync_out for d in infos) and self.master is None:
            self.notes.append("one device: sync cables ignored, recording standalone")
        self._open_tracking_sdk()
        for role in self.roles:
            sid = role.serial or f"device{role.index}"
            config, color_on = self._config(role)
            device = pk.PyK4A(config=config, device_id=role.index)
            self._k4a_call(f"opening device {role.index}", device.open)
            self._devices[sid] = device
            self._configs[sid] = config
            calibration = self._k4a_call(f"reading the calibration of {sid}", lambda d=device: d.calibration_raw)
            calibration_json = calibration.encode() if isinstance(calibration, str) else bytes(calibration)
            tracking = self._make_tracker(sid, calibration_json)
            self.sensors.append(SensorSpec(
                id=sid, serial=role.serial, calibration_json=calibration_json,
                depth_mode=self.depth_mode,
                # colour is in the file only through the SDK's recorder
                color_mode=f"{self.color_format}_{color_on}" if color_on != "OFF" and self.records_mkv
                else "OFF",
                fps=self.fps, wired_sync_mode=role.mode, subordinate_delay_usec=role.delay_usec,
                body_tracking=tracking))

    def _probe(self, index: int) -> DeviceInfo:
        device = self._pk.PyK4A(device_id=index)
        self._k4a_call(f"opening device {index} (in use by another program?)", device.open)
        try:
            serial = self._k4a_call(f"reading the serial of device {index}", lambda: device.serial)
            jack_in, jack_out = self._k4a_call(f"reading the sync jacks of device {index}",
                                               lambda: device.sync_jack_status)
        finally:
            device.close()
        return DeviceInfo(index, str(serial), bool(jack_in), bool(jack_out))

    def _config(self, role: SyncRole):
        pk = self._pk
        color = self.color_resolution
        if role.mode == "MASTER" and color == "OFF":
            color = "720P"
            self.notes.append(f"colour camera on for master {role.serial}: it drives the sync pulses")
        fmt = self.color_format if self.color_resolution != "OFF" else "MJPG"
        depth_on = self.depth_mode != "OFF"
        config = pk.Config(
            color_resolution=getattr(pk.ColorResolution, "OFF" if color == "OFF" else f"RES_{color}"),
            color_format=getattr(pk.ImageFormat, f"COLOR_{fmt}"),
            depth_mode=getattr(pk.DepthMode, self.depth_mode),
            camera_fps=getattr(pk.FPS, f"FPS_{self.fps}"),
            synchronized_images_only=depth_on and color != "OFF",
            wired_sync_mode=getattr(pk.WiredSyncMode, role.mode),
            subordinate_delay_off_master_usec=role.delay_usec,
        )
        return config, color

    def _open_tracking_sdk(self) -> None:
        if not self.want_tracking:
            return
        if self._sdk is None:
            from kinfuse.record.k4abt import sdk_or_reason

            self._sdk, why = sdk_or_reason()
            if self._sdk is None:
                self.notes.append(f"no body tracking, recording depth/colour only: {why}")

    def _make_tracker(self, sid: str, calibration_json: bytes) -> bool:
        if self._sdk is None:
            return False
        try:
            self._trackers[sid] = self._sdk.tracker(calibration_json, self.depth_mode, self.processing_mode)
        except RecordError as e:
            self.notes.append(f"{sid}: no body tracking ({e})")
            return False
        return True

    # -- recording -----------------------------------------------------------------------------

    def start_recording(self, paths: dict[str, Path]) -> None:
        """Create the SDK recorder's files (only with recorder "sdk"); closed in `close`."""
        pk = self._pk
        for sid, device in self._devices.items():
            record = pk.PyK4ARecord(path=str(paths[sid]), config=self._configs[sid], device=device)
            self._k4a_call(f"creating {paths[sid]}", record.create)
            self._records[sid] = record

    def _start(self) -> None:
        """Subordinates first: they wait for the master's first pulse."""
        order = [s.id for s in self.sensors if s.wired_sync_mode != "MASTER"]
        order += [s.id for s in self.sensors if s.wired_sync_mode == "MASTER"]
        for sid in order:
            self._k4a_call(f"starting {sid}", self._devices[sid].start)
            self._started.append(sid)

    def captures(self, stop: Callable[[], bool]) -> Iterator[Capture]:
        pk = self._pk
        self._start()
        period = 1e6 / self.fps
        last: dict[str, int] = {}
        first_wait = max(self.timeout_ms, 5000)  # subordinates wait for the master's start
        while not stop():
            for spec in self.sensors:  # the master first, as the SDK recommends
                sid = spec.id
                device = self._devices[sid]
                timeout = self.timeout_ms if sid in last else first_wait
                try:
                    cap = device.get_capture(timeout=timeout)
                except pk.K4ATimeoutException:
                    hint = (" (is its SYNC IN cable still connected?)" if spec.wired_sync_mode == "SUBORDINATE"
                            else "")
                    raise RecordError(f"{sid}: no capture within {timeout} ms: device unplugged or "
                                      f"stalled{hint}") from None
                except pk.K4AException as e:
                    raise RecordError(f"{sid}: device error ({e or 'K4A error'}): unplugged?") from None
                yield from self._handle(spec, cap, last, period)
        for sid, tracker in self._trackers.items():  # results still in the tracker queues
            for frame in tracker.finish():
                yield Capture(sid, frame.timestamp_usec, bodies=frame)

    def _handle(self, spec: SensorSpec, cap, last: dict[str, int], period: float) -> Iterator[Capture]:
        sid = spec.id
        depth = cap.depth
        ts = cap.depth_timestamp_usec if depth is not None else getattr(cap, "color_timestamp_usec", 0)
        dropped = 0
        if sid in last:
            dropped = max(0, int(round((ts - last[sid]) / period)) - 1)
        last[sid] = ts
        record = self._records.get(sid)
        if record is not None:
            self._k4a_call(f"writing {sid}'s recording (disk full?)", record.write_capture, cap)
        ir = cap.ir if depth is not None else None
        imu = self._imu(sid) if record is None else None
        yield Capture(sid, ts, depth=depth, ir=ir, imu=imu, dropped=dropped)
        tracker = self._trackers.get(sid)
        if tracker is not None and depth is not None:
            for frame in self._track(tracker, cap, depth, ir, ts):
                yield Capture(sid, frame.timestamp_usec, bodies=frame)

    def _track(self, tracker, cap, depth, ir, ts):
        """Hand the native capture over when pyk4a's handle is reachable, else copy the images;
        never block (a full tracker queue skips the capture rather than stall the devices)."""
        from kinfuse.record.k4abt import capsule_pointer

        try:
            pointer = capsule_pointer(cap._capture_handle, CAPTURE_CAPSULE)
        except (TypeError, AttributeError):
            return tracker.submit(depth, ir, ts, block=False)
        import ctypes

        return tracker.submit_handle(ctypes.c_void_p.from_address(pointer).value, block=False)

    def _imu(self, sid: str) -> np.ndarray | None:
        """The IMU samples that arrived since the last capture, (K, 8) with ns timestamps."""
        pk = self._pk
        device = self._devices[sid]
        rows = []
        while len(rows) < 1000:
            try:
                s = device.get_imu_sample(timeout=0)
            except pk.K4ATimeoutException:
                break
            except pk.K4AException:
                break  # IMU trouble does not stop the cameras
            if s is None:
                break
            rows.append((s["acc_timestamp"] * 1000, *s["acc_sample"], s["gyro_timestamp"] * 1000,
                         *s["gyro_sample"]))
        return np.array(rows, dtype=np.float64) if rows else None

    # -- teardown ------------------------------------------------------------------------------

    def close(self) -> None:
        """Close recordings, trackers and devices; keep going past failures, raise the first."""
        first: BaseException | None = None
        for sid, record in list(self._records.items()):
            try:
                record.flush()
                record.close()
            except Exception as e:  # a full disk here must not leave devices running
                first = first or RecordError(f"closing {sid}'s recording failed ({e})")
        self._records.clear()
        for sid, tracker in self._trackers.items():
            if tracker.skipped:
                self.notes.append(f"{sid}: {tracker.skipped} captures not body-tracked (the tracker "
                                  "fell behind; try --processing-mode cuda or a lower fps)")
            tracker.close()
        self._trackers.clear()
        for sid in reversed(self._started):  # the master stops first
            try:
                self._devices[sid].stop()
            except Exception:
                pass
        started = set(self._started)
        self._started.clear()
        for sid, device in self._devices.items():
            if sid not in started:
                try:
                    device.close()
                except Exception:
                    pass
        self._devices.clear()
        if first is not None:
            raise first

    def session_info(self) -> dict:
        return {"recorder": self.recorder, "body_tracking": any(s.body_tracking for s in self.sensors),
                "sync": self.sync if self.master is None else f"master={self.master}"}


__all__ = ["DeviceInfo", "K4aBackend", "SyncRole", "import_pyk4a", "plan_sync"]
