"""Calibration inputs grouped by sensor: body streams, depth (MKV or capture MCAP), IMU gravity.

A directory is a session written by `kinfuse record`: its session.json lists every sensor with
its MKV and body stream (file names in the directory), and those files are the inputs.

Grouping rules (first that applies):
- a body stream's sensor is its header `sensor` (JSONL), or what its reader reports (file stem
  for offline_processor JSON / NTU); a capture MCAP contributes every sensor it holds;
- an MKV is matched to a sensor by, in order: `session.json` in the same folder (the recorder's
  map of sensor ids to serials), its serial when that equals a body stream's sensor id, its file
  stem (`<sensor>.mkv` beside `<sensor>.bodies.jsonl`, as `kinfuse record` writes), else its
  serial (or the stem when it has none).
Two body streams or two depth sources for one sensor are an error naming both files.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kinfuse.calibrate.bodies import SensorBodies
from kinfuse.errors import CalibrationError, FormatError, UsageError
from kinfuse.io.session_doc import read_session


class DepthSource:
    """One sensor's depth frames; opened lazily, streamed."""

    sensor: str
    path: str

    def intrinsics(self):
        raise NotImplementedError

    def frames(self) -> Iterator[tuple[int, np.ndarray]]:
        """(timestamp usec, depth uint16 (H, W) mm)."""
        raise NotImplementedError

    def gravity_down(self) -> np.ndarray | None:
        """Unit vector of gravity (down) in the depth camera frame, or None without an IMU."""
        return None

    def has_depth(self) -> bool:
        """Whether there are depth images at all (an MKV may hold IR or IMU only)."""
        return True


class MkvDepthSource(DepthSource):
    def __init__(self, path: str, sensor: str, time_offset_usec: int = 0):
        self.path, self.sensor, self.time_offset_usec = str(path), sensor, time_offset_usec
        self._intr = None

    def _reader(self):
        from kinfuse.io.mkv import MkvReader

        return MkvReader(self.path)

    def intrinsics(self):
        if self._intr is None:
            with self._reader() as r:
                if r.depth_mode in ("OFF", "PASSIVE_IR"):
                    raise CalibrationError(f"{self.path}: recorded without depth (depth mode "
                                           f"{r.depth_mode}); record with a depth mode for ICP")
                self._intr = r.calibration.depth
        return self._intr

    def frames(self):
        with self._reader() as r:
            for t, d in r.depth_frames():
                yield t + self.time_offset_usec, d

    def has_depth(self) -> bool:
        """A depth mode and at least one DEPTH block: `record --no-depth` keeps the mode's tag
        and an empty DEPTH track. The block count comes from the EBML walk the reader does on
        opening (headers only), so this costs no decoding."""
        with self._reader() as r:
            if r.depth_mode in ("OFF", "PASSIVE_IR"):
                return False
            depth = [t for t in r.structure.tracks.values() if t.name == "DEPTH"]
            return any(t.blocks > 0 for t in depth)

    def ir_frames(self):
        with self._reader() as r:
            for t, ir in r.ir_frames():
                yield t + self.time_offset_usec, ir

    def gravity_down(self):
        with self._reader() as r:
            if r.imu_mode == "OFF" and not any(t["name"] == "IMU" for t in r.tracks):
                return None
            try:
                return r.gravity_in_depth_frame()
            except FormatError:
                return None


class McapDepthSource(DepthSource):
    """Depth of one sensor in a capture MCAP (`/<sensor>/depth`, foxglove.RawImage 16UC1)."""

    def __init__(self, path: str, sensor: str, time_offset_usec: int = 0):
        self.path, self.sensor, self.time_offset_usec = str(path), sensor, time_offset_usec
        self._intr = None

    def _reader(self):
        from kinfuse.io.mcap import McapCaptureReader

        return McapCaptureReader(self.path)

    def intrinsics(self):
        if self._intr is None:
            from kinfuse.camera import CameraCalibration

            with self._reader() as r:
                raw = r.calibration_json(self.sensor)
            if raw is None:
                raise CalibrationError(f"{self.path}: no /{self.sensor}/calibration to turn its "
                                       "depth into points")
            self._intr = CameraCalibration.from_json(raw, path=f"{self.path}:/{self.sensor}").depth
        return self._intr

    def frames(self):
        with self._reader() as r:
            for t, d in r.depth_frames(self.sensor):
                yield t + self.time_offset_usec, d


@dataclass
class SensorInput:
    """Everything given for one sensor."""

    sensor: str
    bodies: SensorBodies | None = None
    bodies_path: str | None = None
    depth: DepthSource | None = None
    serial: str | None = None
    other_paths: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)


def _session_serials(folder: Path) -> dict[str, str]:
    """serial -> sensor id from a recorder's session.json, if there is one we can read."""
    try:
        session = read_session(folder)
    except FormatError:
        return {}
    return {s.serial: s.id for s in session.sensors if s.serial} if session else {}


def _load_bodies(path: str, sensor: str | None = None) -> SensorBodies:
    from kinfuse.io import open_stream

    with open_stream(path, sensor=sensor) as s:
        bodies = SensorBodies.from_frames(s.info.sensor, s.info.joint_set, iter(s),
                                          s.info.time_offset_usec)
        bodies.warnings = list(s.warnings) + bodies.warnings
    return bodies


def session_files(folder) -> tuple[list[str], dict[str, list[str]]]:
    """The inputs of a session directory written by `kinfuse record`: every sensor's body stream
    and MKV as its session.json lists them. Returns (paths, warnings per sensor id)."""
    folder = Path(folder)
    session = read_session(folder)  # paths checked to stay inside the folder
    if session is None:
        raise FormatError(str(folder), None, "is a directory without session.json; give a "
                          "session directory written by kinfuse record, or the files")
    path = folder / "session.json"
    if not session.sensors:
        raise FormatError(str(path), "sensors", "lists no sensors")
    paths: list[str] = []
    warnings: dict[str, list[str]] = {}
    status = session.status
    for k, sensor in enumerate(session.sensors):
        sid, entry = sensor.id, sensor.entry
        notes = warnings.setdefault(sid, [])
        if status not in (None, "complete"):
            notes.append(f"sensor {sid}: session {folder.name} is {status!r}, not complete")
        bodies, mkv = sensor.bodies, sensor.mkv
        if bodies:
            if not bodies.is_file():
                raise FormatError(str(path), f"sensors[{k}].bodies",
                                  f"names {bodies.name}, which is not in {folder}")
            paths.append(str(bodies))
        else:
            notes.append(f"sensor {sid}: recorded without body tracking (no body stream)")
        if mkv and mkv.is_file():
            if str(entry.get("depth_mode", "")).upper() in ("OFF", "PASSIVE_IR"):
                notes.append(f"sensor {sid}: {mkv.name} has no depth (depth mode "
                             f"{entry['depth_mode']})")
            paths.append(str(mkv))
        elif mkv:
            notes.append(f"sensor {sid}: {mkv.name} listed in session.json is missing; no depth")
    return paths, warnings


def _expand(paths) -> tuple[list[str], dict[str, list[str]]]:
    """Paths with session directories replaced by their files."""
    out, warnings = [], {}
    for p in paths:
        if Path(p).is_dir():
            files, notes = session_files(p)
            out += files
            for k, v in notes.items():
                warnings.setdefault(k, []).extend(v)
        else:
            out.append(str(p))
    return out, warnings


def group_inputs(paths, progress=None) -> dict[str, SensorInput]:
    """Read the body streams and open the depth sources of every input (files, or session
    directories), grouped by sensor."""
    from kinfuse.io import detect_kind

    out: dict[str, SensorInput] = {}
    mkvs: list[str] = []
    paths, session_warnings = _expand(paths)

    def slot(sensor: str) -> SensorInput:
        return out.setdefault(sensor, SensorInput(sensor))

    def add_bodies(b: SensorBodies, path: str):
        s = slot(b.sensor)
        if s.bodies is not None:
            # bad input (exit 2), as fuse says it: the same streams must fail the same way
            raise UsageError(f"{path}: sensor {b.sensor!r} is given twice (also "
                             f"{s.bodies_path}); give one body stream per sensor")
        s.bodies, s.bodies_path = b, path
        s.warnings += b.warnings

    for i, p in enumerate(paths):
        if progress:
            progress(i, len(paths), Path(p).name)
        try:
            kind = detect_kind(p)
        except FormatError as e:
            # Measured poses are the one calibrate input that is not a recording: say how to pass them.
            if Path(p).suffix.lower() in (".yaml", ".yml", ".json") and Path(p).is_file():
                raise FormatError(p, e.where, f"{e.expected}; if it holds measured sensor poses, "
                                  "add --method manual") from None
            raise
        if kind == "mkv":
            mkvs.append(p)
        elif kind == "mcap":
            from kinfuse.io.mcap import McapCaptureReader

            with McapCaptureReader(p) as r:
                sensors = list(r.sensors)
                with_depth = {s for s in sensors if _mcap_has_depth(r, s)}
            if not sensors:
                raise FormatError(p, None, "capture MCAP without any /<sensor>/bodies channel")
            for sensor in sensors:
                try:
                    add_bodies(_load_bodies(p, sensor), p)
                except FormatError:
                    if sensor not in with_depth:
                        raise
                if sensor in with_depth:
                    b = slot(sensor).bodies
                    _set_depth(slot(sensor), McapDepthSource(
                        p, sensor, b.time_offset_usec if b is not None else 0))
        elif kind in ("bodies_jsonl", "k4abt_json", "ntu"):
            add_bodies(_load_bodies(p), p)
        else:
            raise FormatError(p, None, f"is a {kind} file; calibrate takes body streams, MKV "
                                       "recordings and capture MCAPs")
    known = set(out)
    for p in mkvs:
        from kinfuse.io.mkv import MkvReader

        with MkvReader(p) as r:
            serial = r.serial
        sensor = mkv_sensor(p, serial, known)
        s = slot(sensor)
        s.serial = serial
        offset = s.bodies.time_offset_usec if s.bodies is not None else 0
        _set_depth(s, MkvDepthSource(p, sensor, offset))
    for sid, notes in session_warnings.items():
        if notes:
            slot(sid).warnings += notes
    if progress:
        progress(len(paths), len(paths), "inputs read")
    return out


def apply_time_offsets(sensors: dict[str, SensorInput], offsets: dict[str, int]) -> None:
    """Replace the stream offsets of the named sensors (body times and depth alike)."""
    unknown = sorted(set(offsets) - set(sensors))
    if unknown:
        from kinfuse.errors import UsageError

        raise UsageError(f"--time-offset names unknown sensor(s) {', '.join(unknown)} "
                         f"(inputs have {', '.join(sensors)})")
    for name, off in offsets.items():
        s = sensors[name]
        b = s.bodies
        if b is not None:
            b.t_usec = b.t_usec - b.time_offset_usec + int(off)
            b.time_offset_usec = int(off)
        if s.depth is not None and hasattr(s.depth, "time_offset_usec"):
            s.depth.time_offset_usec = int(off)


def _mcap_has_depth(reader, sensor: str) -> bool:
    has = getattr(reader, "has_depth", None)
    if callable(has):
        return bool(has(sensor))
    topics = getattr(reader, "topics", None)
    if topics is not None:
        return f"/{sensor}/depth" in set(topics)
    return True


def _set_depth(s: SensorInput, src: DepthSource) -> None:
    if s.depth is not None:
        raise UsageError(f"{src.path}: a second depth source for sensor {s.sensor!r} (also "
                         f"{s.depth.path}); give one per sensor")
    s.depth = src


def mkv_sensor(path: str, serial: str | None, known: set[str]) -> str:
    """The sensor id of an MKV (see the module docstring for the order of the rules)."""
    p = Path(path)
    by_serial = _session_serials(p.parent)
    if serial and serial in by_serial:
        return by_serial[serial]
    if serial and serial in known:
        return serial
    stem = p.name.split(".", 1)[0]
    if stem in known:
        return stem
    return serial or stem


def sensor_inputs(inputs, progress=None) -> dict[str, SensorInput]:
    """SensorInputs by sensor from paths (grouped, see the module docstring) or given ones."""
    items = list(inputs)
    if items and all(isinstance(i, SensorInput) for i in items):
        return {i.sensor: i for i in items}
    if not items:
        raise UsageError("no inputs: give the body streams (and MKVs for ICP) of two or more sensors")
    return group_inputs(items, progress)
