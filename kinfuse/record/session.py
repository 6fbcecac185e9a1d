"""The session writer: one Backend's captures -> `<sensor>.mkv` + `<sensor>.bodies.jsonl` + session.json.

A session directory holds, per sensor, the MKV (Azure Kinect layout: depth, IR, IMU, the factory
calibration) and the body stream (only for sensors with body tracking), plus `session.json`
describing the sensors, their modes and sync roles, the start time and the backend, and the
ground-truth paths a simulated backend writes in `finish`. With `mcap`, also `session.mcap`: every
sensor's bodies, factory calibration and depth in one capture MCAP (kinfuse.io.mcap), its log
times from session.json's start_time_utc plus each sensor's device time since its first capture.

Every file is written under a `.partial` name and renamed when it was closed properly; a stop
(the `stop` callable, e.g. set by a SIGINT handler), a time limit or the end of the backend's
captures all finalise every file (MKV cues written, JSONL flushed). A full disk, any other OSError
or a device error (RecordError from the backend) ends the run with a RecordError after closing
the files with what was recorded; session.json then says `"status": "failed"`.

A backend that records the MKV itself (the live k4a backend, through the SDK's recorder) sets
`records_mkv = True` and provides `start_recording(paths: dict[sensor id, Path])`; it must close
those files in `close()`. The writer then only counts its depth frames.
"""

from __future__ import annotations

import errno
import os
import re
import shutil
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import orjson

from kinfuse import __version__
from kinfuse.errors import KinfuseError, OutputError, RecordError, UsageError
from kinfuse.io.base import AtomicOutput
from kinfuse.io.bodies_jsonl import BodiesJsonlWriter
from kinfuse.record.backend import Backend, Capture, SensorSpec, SessionSummary

SESSION_FILE = "session.json"
MCAP_FILE = "session.mcap"
SESSION_VERSION = 1
RESERVE_FILE = ".session.reserve"  # removed just before the final session.json is written
RESERVE_BYTES = 256 * 1024  # session.json of many sensors is a few kB; a file system block more
_SAFE_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")


@dataclass
class SensorStats:
    """Live counters for one sensor (what the CLI's display shows)."""

    id: str
    serial: str = ""
    frames: int = 0  # depth captures in the MKV
    body_frames: int = 0  # lines in the body stream
    bodies: int = 0  # bodies in the latest body frame
    body_ids: set = field(default_factory=set)  # every body id seen
    dropped: int = 0  # frames the device reported dropped
    imu_samples: int = 0
    mkv_bytes: int = 0
    bodies_bytes: int = 0
    first_usec: int | None = None  # device time of the first capture
    last_usec: int | None = None
    fps: float = 0.0  # depth frames written per wall-clock second, recent window
    body_tracking: bool = True
    _recent: deque = field(default_factory=lambda: deque(maxlen=64), repr=False)

    @property
    def duration_s(self) -> float:
        if self.first_usec is None or self.last_usec is None:
            return 0.0
        return (self.last_usec - self.first_usec) / 1e6

    @property
    def bytes(self) -> int:
        return self.mkv_bytes + self.bodies_bytes

    def as_dict(self) -> dict:
        return {"serial": self.serial, "frames": self.frames, "body_frames": self.body_frames,
                "bodies_seen": len(self.body_ids), "dropped": self.dropped,
                "imu_samples": self.imu_samples, "mkv_bytes": self.mkv_bytes,
                "bodies_bytes": self.bodies_bytes, "first_timestamp_usec": self.first_usec,
                "last_timestamp_usec": self.last_usec, "duration_s": round(self.duration_s, 3),
                "body_tracking": self.body_tracking}


class _WriteFailed(Exception):
    def __init__(self, path: Path, error: OSError):
        self.path, self.error = path, error


def _open_mkv(path: Path, spec: SensorSpec, ir: bool, start_offset_usec: int):
    """The MKV writer for one sensor (a seam for tests: they swap in writers that fail). It
    writes `<path>.partial` and renames it into place on a clean close."""
    from kinfuse.io.mkv_writer import MkvWriter

    return MkvWriter(
        path, spec.calibration_json, spec.serial, depth_mode=spec.depth_mode, fps=spec.fps,
        ir=ir, imu=True, wired_sync_mode=spec.wired_sync_mode,
        subordinate_delay_ns=spec.subordinate_delay_usec * 1000,
        depth_delay_ns=spec.depth_delay_usec * 1000, start_offset_ns=start_offset_usec * 1000,
    )


class _SensorOutput:
    """The files of one sensor. The MKV opens at the sensor's first depth or IMU data, when it
    is known whether IR comes along and where the recording starts in device time."""

    def __init__(self, out_dir: Path, spec: SensorSpec, external_mkv: bool):
        self.spec = spec
        self.mkv_path = out_dir / f"{spec.id}.mkv"
        self.mkv_tmp = out_dir / f"{spec.id}.mkv.partial"
        self.bodies_path = out_dir / f"{spec.id}.bodies.jsonl" if spec.body_tracking else None
        self.external_mkv = external_mkv
        self.mkv = None
        self.has_ir = False
        self.start_offset_usec = spec.start_offset_usec
        self.stats = SensorStats(spec.id, spec.serial, body_tracking=spec.body_tracking)
        self.bodies = None
        self.mcap = None  # the session's capture MCAP, when recording one (shared by sensors)
        self.mcap_path = out_dir / MCAP_FILE
        if self.bodies_path is not None:
            self.bodies = self._guard(self.bodies_path, lambda: BodiesJsonlWriter(
                self.bodies_path, spec.id, spec.joint_set, serial=spec.serial,
                depth_mode=spec.depth_mode))

    def _guard(self, path: Path, fn):
        try:
            return fn()
        except (OSError, OutputError) as e:
            raise _WriteFailed(path, e) from e
        except ValueError as e:  # the writer refused the data: a backend bug, say which sensor
            raise RecordError(f"{path}: {e}") from None

    def _ensure_mkv(self, cap: Capture | None) -> None:
        if self.mkv is not None or self.external_mkv:
            return
        first = self.spec.start_offset_usec
        if cap is not None:
            # k4arecorder's start offset is the device time of the first block (IMU included)
            earliest = cap.timestamp_usec
            if cap.imu is not None and len(cap.imu):
                earliest = min(earliest, int(cap.imu[:, 0].min()) // 1000)
            first = min(first, earliest) if first else earliest
        self.start_offset_usec = first
        self.has_ir = cap is not None and cap.ir is not None
        self.mkv = self._guard(self.mkv_path, lambda: _open_mkv(self.mkv_path, self.spec, self.has_ir, first))

    def write(self, cap: Capture, limit_usec: int | None) -> None:
        st = self.stats
        if st.first_usec is None:
            st.first_usec = cap.timestamp_usec
            if self.mcap is not None:  # its log times count from here, as session.json says
                self.mcap.sensor_started(self.spec.id, st.first_usec)
        cutoff = None if limit_usec is None else limit_usec - _period(self.spec) // 2
        within = cutoff is None or cap.timestamp_usec - st.first_usec < cutoff
        st.dropped += cap.dropped
        if cap.depth is not None and within:
            self._ensure_mkv(cap)
            if self.mkv is not None:
                ir = cap.ir if self.has_ir else None
                self._guard(self.mkv_path, lambda: self.mkv.write_capture(cap.timestamp_usec, cap.depth, ir))
            if self.mcap is not None:
                self._guard(self.mcap_path, lambda: self.mcap.write_depth(
                    self.spec.id, cap.timestamp_usec, cap.depth))
            st.frames += 1
            st._recent.append(time.monotonic())
            st.last_usec = cap.timestamp_usec
        if cap.imu is not None and len(cap.imu) and within:
            self._ensure_mkv(cap)
            imu = cap.imu[cap.imu[:, 0] // 1000 >= self.start_offset_usec]
            if self.mkv is not None and len(imu):
                self._guard(self.mkv_path, lambda: self.mkv.write_imu(imu))
            st.imu_samples += len(imu)
        if cap.bodies is not None and self.bodies is not None:
            frame = cap.bodies
            if cutoff is None or frame.timestamp_usec - st.first_usec < cutoff:
                self._guard(self.bodies_path, lambda: self.bodies.write(frame))
                if self.mcap is not None:
                    self._guard(self.mcap_path, lambda: self.mcap.write_bodies(self.spec.id, frame))
                st.body_frames += 1
                st.bodies = frame.n_bodies
                st.body_ids.update(frame.ids.tolist())
                if st.last_usec is None or frame.timestamp_usec > st.last_usec:
                    st.last_usec = frame.timestamp_usec
        if self.mkv is not None:
            st.mkv_bytes = int(self.mkv.bytes_written)
        elif self.external_mkv and self.mkv_tmp.exists():
            st.mkv_bytes = self.mkv_tmp.stat().st_size
        if self.bodies is not None:
            st.bodies_bytes = self.bodies.file.tell()

    def update_fps(self, now: float, window_s: float = 2.0) -> None:
        recent = [t for t in self.stats._recent if now - t <= window_s]
        span = recent[-1] - recent[0] if len(recent) > 2 else 0.0
        self.stats.fps = (len(recent) - 1) / span if span > 0 else 0.0

    def close(self) -> list[str]:
        """Finalise both files; returns what could not be finalised (they stay `.partial`)."""
        problems = []
        try:
            self._ensure_mkv(None)  # a sensor that delivered nothing still gets its calibration
            if self.mkv is not None:
                mkv, self.mkv = self.mkv, None
                mkv.close()
                self.stats.mkv_bytes = _size(self.mkv_path)
        except (OSError, _WriteFailed, KinfuseError) as e:
            problems.append(f"{self.mkv_path.name}: {_reason(e)}")
        if self.bodies is not None:
            bodies, self.bodies = self.bodies, None
            try:
                bodies.close()
                self.stats.bodies_bytes = _size(self.bodies_path)
            except (OSError, OutputError) as e:
                problems.append(f"{self.bodies_path.name}: {_reason(e)}")
        return problems

    def finish_external(self) -> list[str]:
        """After the backend closed its own recording: rename it into place."""
        if not self.external_mkv:
            return []
        if not self.mkv_tmp.exists():
            return [f"{self.mkv_path.name}: the device recorder wrote no file"]
        self.stats.mkv_bytes = self.mkv_tmp.stat().st_size
        os.replace(self.mkv_tmp, self.mkv_path)
        return []


def _size(*paths: Path) -> int:
    for p in paths:
        if p.exists():
            return p.stat().st_size
    return 0


def _reason(e: BaseException) -> str:
    if isinstance(e, _WriteFailed):
        e = e.error
    if isinstance(e, OutputError):
        return "disk full" if "No space left" in str(e) else str(e)
    if isinstance(e, OSError):
        if e.errno == errno.ENOSPC:
            return "disk full"
        return e.strerror or str(e)
    return str(e)


def prepare_session_dir(out_dir: Path, force: bool) -> list[Path]:
    """Refuse a directory that already holds files unless `force`, which removes the files of an
    earlier session (and only those). Returns the directories it created (outermost first)."""
    if out_dir.exists() and not out_dir.is_dir():
        raise UsageError(f"{out_dir}: exists and is not a directory")
    if out_dir.is_dir() and any(out_dir.iterdir()):
        if not force:
            what = "a session" if (out_dir / SESSION_FILE).exists() else "files"
            raise UsageError(f"{out_dir}: already holds {what}; use --force to replace it")
        for p in out_dir.iterdir():
            name = p.name
            if p.is_dir() and name == "truth":
                shutil.rmtree(p)
            elif p.is_file() and (name in (SESSION_FILE, RESERVE_FILE, MCAP_FILE)
                                  or name.endswith((".mkv", ".partial"))
                                  or name.endswith(".bodies.jsonl")):
                p.unlink()
    created = [p for p in (*reversed(out_dir.parents), out_dir) if not p.exists()]
    out_dir.mkdir(parents=True, exist_ok=True)
    return created


def _remove_empty(created: list[Path]) -> None:
    """Undo prepare_session_dir's directories when a recording failed before writing anything."""
    for d in reversed(created):
        try:
            d.rmdir()
        except OSError:  # not empty (or gone): it holds what was recorded
            return


def _check_sensors(sensors: list[SensorSpec]) -> None:
    if not sensors:
        raise RecordError("the device backend has no sensors")
    seen = set()
    for s in sensors:
        if not _SAFE_ID.fullmatch(s.id):
            raise RecordError(f"sensor id {s.id!r} cannot be a file name (letters, digits, _ . -)")
        if s.id in seen:
            raise RecordError(f"two sensors share the id {s.id!r}")
        seen.add(s.id)


def _utc(ts: float, pinned_after_s: float = 0.0) -> str:
    # SOURCE_DATE_EPOCH (the reproducible-builds convention) pins the clock, so that a simulated
    # session is regenerated bit for bit (`make sample-data`); a time later in the session is
    # then the pinned start plus `pinned_after_s` (its device time), not the start again
    pinned = os.environ.get("SOURCE_DATE_EPOCH")
    if pinned:
        ts = float(pinned) + pinned_after_s
    return datetime.fromtimestamp(ts, timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _device_span_s(outputs: dict) -> float:
    """Device time from the session's first capture to its last (any sensor)."""
    firsts = [o.stats.first_usec for o in outputs.values() if o.stats.first_usec is not None]
    lasts = [o.stats.last_usec for o in outputs.values() if o.stats.last_usec is not None]
    return (max(lasts) - min(firsts)) / 1e6 if firsts and lasts else 0.0


def _session_doc(backend: Backend, outputs: dict[str, _SensorOutput], started: float, status: str,
                 truth: dict, notes: list[str], error: str | None, mcap: bool = False) -> dict:
    doc = {"kinfuse": "session", "version": SESSION_VERSION, "kinfuse_version": __version__,
           "device_backend": backend.name, "status": status, "start_time_utc": _utc(started),
           "end_time_utc": _utc(time.time(), _device_span_s(outputs))}
    sensors = []
    for o in outputs.values():
        s = o.spec
        entry = {"id": s.id, "serial": s.serial, "depth_mode": s.depth_mode, "color_mode": s.color_mode,
                 "fps": s.fps, "wired_sync_mode": s.wired_sync_mode,
                 "subordinate_delay_usec": s.subordinate_delay_usec,
                 "depth_delay_usec": s.depth_delay_usec, "start_offset_usec": o.start_offset_usec,
                 "joint_set": s.joint_set.name, "mkv": o.mkv_path.name,
                 "bodies": o.bodies_path.name if o.bodies_path else None}
        entry.update(o.stats.as_dict())
        sensors.append(entry)
    doc["sensors"] = sensors
    if mcap:
        doc["mcap"] = MCAP_FILE
    for k, v in backend.session_info().items():
        doc.setdefault(k, v)
    doc["truth"] = truth
    doc["notes"] = notes
    if error:
        doc["error"] = error
    return doc


def _write_json(path: Path, doc: dict) -> None:
    with AtomicOutput(path) as f:
        f.write(orjson.dumps(doc, option=orjson.OPT_INDENT_2 | orjson.OPT_SERIALIZE_NUMPY))
        f.write(b"\n")


def record_session(
    backend: Backend,
    out_dir,
    seconds: float | None = None,
    force: bool = False,
    stop: Callable[[], bool] | None = None,
    progress=None,
    *,
    monitor: Callable[[dict[str, SensorStats]], None] | None = None,
    monitor_interval_s: float = 0.25,
    publish=None,
    mcap: bool = False,
) -> SessionSummary:
    """Record `backend` into the session directory `out_dir` until it is exhausted, `seconds` of
    device time have been recorded per sensor, or `stop()` returns True.

    `progress(done_s, total_s, note)` and `monitor(stats per sensor)` are called a few times a
    second. `publish` (record --publish: an open kinfuse.record.publish.RigPublisher, closed by
    its owner) declares the sensors, then is called with (sensor id, BodyFrame) for every body
    frame as it is written. `mcap`: also write session.mcap (every sensor's bodies,
    calibration and depth). Raises UsageError for an existing session (without `force`) and
    RecordError when recording fails; the files written until then are closed and kept.
    """
    out = Path(out_dir)
    created = prepare_session_dir(out, force)
    run = _Run(backend, out, seconds, stop or (lambda: False), progress, monitor, monitor_interval_s,
               mcap)
    try:
        backend.__enter__()
    except BaseException:
        _remove_empty(created)
        raise
    try:
        sensors = list(backend.sensors)
        _check_sensors(sensors)
        if publish is not None:
            run.on_bodies = publish.declare(sensors)
    except BaseException:
        backend.__exit__(None, None, None)
        _remove_empty(created)
        raise
    run.record(sensors)  # closes the backend
    return run.conclude()


class _Run:
    """One recording: the capture loop, then finalising files, session.json and the outcome."""

    def __init__(self, backend, out, seconds, stop, progress, monitor, monitor_interval_s,
                 mcap: bool = False):
        self.backend, self.out, self.seconds, self.stop = backend, out, seconds, stop
        self.with_mcap, self.mcap = mcap, None
        self.progress, self.monitor, self.interval_s = progress, monitor, monitor_interval_s
        self.limit_usec = None if seconds is None else int(round(seconds * 1e6))
        self.started = time.time()
        self.outputs: dict[str, _SensorOutput] = {}
        self.error: RecordError | None = None
        self.problems: list[str] = []
        self.user_stopped = self.hard_stop = False
        self.on_bodies: Callable | None = None

    def should_stop(self) -> bool:
        if self.stop():
            self.user_stopped = True
            return True
        if self.limit_usec is None:
            return False
        active = [o for o in self.outputs.values() if o.stats.first_usec is not None]
        return bool(active) and all(_reached(o, self.limit_usec) for o in active)

    def record(self, sensors: list[SensorSpec]) -> None:
        backend = self.backend
        external = bool(getattr(backend, "records_mkv", False))
        try:
            self._reserve()
            for s in sensors:
                self.outputs[s.id] = _SensorOutput(self.out, s, external)
            if self.with_mcap:
                self.mcap = self._open_mcap(sensors)
                for o in self.outputs.values():
                    o.mcap = self.mcap
            self.write_session("recording", {}, [])
            if external:
                backend.start_recording({sid: o.mkv_tmp for sid, o in self.outputs.items()})
            last_report = 0.0
            for cap in backend.captures(self.should_stop):
                o = self.outputs.get(cap.sensor)
                if o is None:
                    raise RecordError(f"the device backend delivered a capture of unknown sensor {cap.sensor!r}")
                written = o.stats.body_frames
                o.write(cap, self.limit_usec)
                if self.on_bodies is not None and o.stats.body_frames > written:
                    self.on_bodies(cap.sensor, cap.bodies)
                now = time.monotonic()
                if now - last_report >= self.interval_s:
                    last_report = now
                    self.report(now)
        except _WriteFailed as e:
            self.error = RecordError(f"writing {e.path} failed: {_reason(e)}; stopped, the files keep "
                                     "what was recorded until then")
        except RecordError as e:
            self.error = e
        except OSError as e:
            self.error = RecordError(f"recording failed: {_reason(e)}; the files keep what was recorded")
        except KeyboardInterrupt:
            self.hard_stop = True  # a second Ctrl-C: finalise, say so in session.json, re-raise
        finally:  # also on unexpected errors, which keep their traceback
            for o in self.outputs.values():
                self.problems += o.close()
            if self.mcap is not None:
                mcap, self.mcap = self.mcap, None
                try:
                    mcap.close()
                except (OSError, OutputError) as e:
                    self.problems.append(f"{MCAP_FILE}: {_reason(e)}")
            try:
                backend.__exit__(None, None, None)
            except (RecordError, OSError) as e:
                self.problems.append(f"closing the {backend.name} backend: {_reason(e)}")
        for o in self.outputs.values():  # an external recorder has finalised its files now
            try:
                self.problems += o.finish_external()
            except OSError as e:
                self.problems.append(f"{o.mkv_path.name}: {_reason(e)}")

    def conclude(self) -> SessionSummary:
        truth: dict = {}
        if self.error is None and not self.problems and not self.hard_stop:
            try:
                truth = self.backend.finish(self.out)
            except OSError as e:
                self.error = RecordError(f"writing the backend's side outputs failed: {_reason(e)}")
        notes = list(getattr(self.backend, "notes", []))
        if self.problems:
            notes.append("not finalised (left as .partial): " + "; ".join(self.problems))
        if self.error or self.problems:
            kept = sorted(p.name for p in self.out.iterdir() if p.is_file()
                          and p.name not in (SESSION_FILE, RESERVE_FILE))
            notes.append("kept: " + (", ".join(kept) if kept else "nothing"))
        status = "failed" if self.error or self.problems else (
            "interrupted" if self.user_stopped or self.hard_stop else "complete")
        self.report(time.monotonic())
        self._release()  # the space kept for this last session.json, should the disk be full
        try:
            self.write_session(status, truth, notes)
        except (OSError, OutputError) as e:
            self.problems.append(f"{SESSION_FILE}: {_reason(e)}")
        if self.hard_stop:
            raise KeyboardInterrupt
        if self.error is not None:
            raise self.error
        if self.problems:
            raise RecordError(f"{self.out}: recording stopped but some files could not be finalised: "
                              + "; ".join(self.problems))
        return SessionSummary(
            session_dir=self.out,
            sensors={sid: {**o.stats.as_dict(), "mkv": str(o.mkv_path),
                           "bodies": str(o.bodies_path) if o.bodies_path else None,
                           "wired_sync_mode": o.spec.wired_sync_mode,
                           "subordinate_delay_usec": o.spec.subordinate_delay_usec}
                     for sid, o in self.outputs.items()},
            truth=truth, interrupted=self.user_stopped, notes=notes)

    def _open_mcap(self, sensors: list[SensorSpec]):
        from kinfuse.io.mcap import McapCaptureWriter

        path = self.out / MCAP_FILE
        try:
            w = McapCaptureWriter(path, start_time_utc=_utc(self.started),
                                  clock_source=f"{SESSION_FILE} start_time_utc")
            for s in sensors:
                w.add_sensor(s.id, s.calibration_json, s.joint_set)
        except (OSError, OutputError) as e:
            raise _WriteFailed(path, e) from e
        except ValueError as e:
            raise RecordError(f"{path}: {e}") from None
        return w

    def _reserve(self) -> None:
        """Keep room for the final session.json: a full disk must still let it say "failed"."""
        try:
            with open(self.out / RESERVE_FILE, "wb") as f:
                f.write(bytes(RESERVE_BYTES))
                f.flush()
                os.fsync(f.fileno())
        except OSError as e:
            raise RecordError(f"{self.out}: no room to record ({_reason(e)})") from None

    def _release(self) -> None:
        try:
            os.unlink(self.out / RESERVE_FILE)
        except FileNotFoundError:
            pass

    def write_session(self, status: str, truth: dict, notes: list[str]) -> None:
        doc = _session_doc(self.backend, self.outputs, self.started, status, truth, notes,
                           str(self.error) if self.error else None, self.with_mcap)
        _write_json(self.out / SESSION_FILE, doc)

    def report(self, now: float) -> None:
        _report(self.outputs, now, self.seconds, self.progress, self.monitor)


def _period(spec: SensorSpec) -> int:
    return int(1e6 / max(spec.fps, 1))


def _reached(o: _SensorOutput, limit_usec: int) -> bool:
    """A sensor is done when its next frame would fall past the cut-off (half a frame before the
    limit, so that S seconds at F fps are S x F frames whatever the timestamp jitter)."""
    st = o.stats
    period = _period(o.spec)
    return st.last_usec is not None and st.last_usec - st.first_usec >= limit_usec - period // 2 - period


def _report(outputs, now, seconds, progress, monitor) -> None:
    for o in outputs.values():
        o.update_fps(now)
    if monitor is not None:
        monitor({sid: o.stats for sid, o in outputs.items()})
    if progress is not None:
        done = max((o.stats.duration_s for o in outputs.values()), default=0.0)
        frames = sum(o.stats.frames for o in outputs.values())
        progress(round(done, 2), seconds, f"{frames} frames")


__all__ = ["SESSION_FILE", "SensorStats", "prepare_session_dir", "record_session"]
