"""Replay existing Azure Kinect MKV recordings (k4arecorder's or kinfuse's) as a capture source.

`PlaybackBackend([a.mkv, b.mkv])` yields every file's depth + IR captures and IMU samples in time
order, with the factory calibration, modes and sync role each file carries, so that the session
writer produces a kinfuse session from them. With the Body Tracking SDK installed (see
kinfuse.record.k4abt) each file's captures are tracked offline, which is how to get body streams
for recordings made with k4arecorder; nothing is dropped, the tracker is waited for. Without the
SDK the session has no body streams, said in `notes`. Colour tracks are not copied. Each output
is named by its input's sensor name (its id in a session.json beside it, else the file stem).
"""

from __future__ import annotations

import heapq
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from kinfuse.errors import FormatError, RecordError, UsageError
from kinfuse.io.mkv import MkvReader
from kinfuse.record.backend import Backend, Capture, SensorSpec

TRACKED_DEPTH_MODES = ("NFOV_2X2BINNED", "NFOV_UNBINNED", "WFOV_2X2BINNED", "WFOV_UNBINNED")


class PlaybackBackend(Backend):
    """Existing recordings through the same pipeline as live devices."""

    name = "playback"

    def __init__(self, mkv_paths, body_tracking: bool = True, processing_mode: str = "gpu",
                 k4abt_sdk=None):
        self.paths = [Path(p) for p in mkv_paths]
        if not self.paths:
            raise UsageError("playback needs at least one recording (--from FILE.mkv)")
        if len({p.resolve() for p in self.paths}) != len(self.paths):
            raise UsageError("the same recording is given twice")
        self.want_tracking = body_tracking
        self.processing_mode = processing_mode
        self._sdk = k4abt_sdk
        self.sensors: list[SensorSpec] = []
        self.notes: list[str] = []
        self._opened: list[MkvReader] = []
        self._readers: dict[str, MkvReader] = {}  # sensor id -> reader
        self._trackers: dict[str, object] = {}

    def open(self) -> None:
        readers = self._opened
        for path in self.paths:
            readers.append(MkvReader(path))  # FormatError names a missing or broken file
        sdk = self._tracking_sdk()
        for sid, r in zip(_sensor_names(self.paths, readers), readers, strict=True):
            if sid in self._readers:
                raise UsageError(f"two recordings would both be sensor {sid!r}: rename one file")
            if r.calibration_json is None:
                raise FormatError(r.path, "attachments", "no calibration.json attachment to replay with")
            if r.depth_mode in ("OFF", "PASSIVE_IR"):
                raise FormatError(r.path, "tag K4A_DEPTH_MODE", f"no depth to replay (depth mode {r.depth_mode})")
            self._readers[sid] = r
            tracking = self._tracker(sid, r, sdk)
            depth_track = next((t for t in r.tracks if t["name"] == "DEPTH"), {})
            self.sensors.append(SensorSpec(
                id=sid, serial=r.serial or "", calibration_json=r.calibration_json,
                depth_mode=r.depth_mode, color_mode="OFF", fps=int(round(depth_track.get("fps", 30))),
                wired_sync_mode=r.wired_sync_mode,
                subordinate_delay_usec=r.subordinate_delay_ns // 1000,
                depth_delay_usec=r.depth_delay_ns // 1000, start_offset_usec=r.start_offset_usec,
                body_tracking=tracking))
            if r.color_mode != "OFF":
                self.notes.append(f"{sid}: colour track ({r.color_mode}) not copied")
        self.length_s = max((r.duration_usec for r in readers), default=0) / 1e6 or None

    def _tracking_sdk(self):
        if not self.want_tracking:
            return None
        if self._sdk is None:
            from kinfuse.record.k4abt import sdk_or_reason

            self._sdk, why = sdk_or_reason()
            if self._sdk is None:
                self.notes.append(f"no body tracking, the session has no body streams: {why}")
        return self._sdk

    def _tracker(self, sid: str, r: MkvReader, sdk) -> bool:
        if sdk is None:
            return False
        if r.depth_mode not in TRACKED_DEPTH_MODES or r.ir_mode == "OFF":
            self.notes.append(f"{sid}: no body tracking (it needs depth and IR; the file has depth "
                              f"{r.depth_mode}, IR {r.ir_mode})")
            return False
        try:
            self._trackers[sid] = sdk.tracker(r.calibration_json, r.depth_mode, self.processing_mode)
        except RecordError as e:
            self.notes.append(f"{sid}: no body tracking ({e})")
            return False
        return True

    def _stream(self, sid: str, r: MkvReader) -> Iterator[Capture]:
        """One file's captures with the IMU samples up to each capture's time attached."""
        imu = r.iter_imu()
        pending = np.empty((0, 8))
        # Drops are gaps against the cadence the file was recorded at (the same rule as
        # `kinfuse inspect`): a recording may keep fewer depth frames than the device's fps tag
        # says (a 30 fps device recorded at 1 depth frame a second drops nothing).
        period = r.frame_period_usec("DEPTH") or 1e6 / max(
            next(s.fps for s in self.sensors if s.id == sid), 1)
        last = None
        for ts, depth, ir in r.captures():
            while pending.size == 0 or pending[-1, 0] <= ts * 1000:
                chunk = next(imu, None)
                if chunk is None:
                    break
                pending = np.concatenate([pending, chunk])
            now = pending[:, 0] <= ts * 1000
            samples, pending = pending[now], pending[~now]
            gap = 0 if last is None else ts - last
            dropped = int(round(gap / period)) - 1 if gap > 1.5 * period else 0
            last = ts
            if depth is None:
                continue  # an IR frame without its depth: nothing to replay
            yield Capture(sid, ts, depth=depth, ir=ir, imu=samples if len(samples) else None,
                          dropped=dropped)
        rest = np.concatenate([pending, *imu])  # IMU samples after the last capture
        if len(rest) and last is not None:
            yield Capture(sid, last, imu=rest)

    def captures(self, stop: Callable[[], bool]) -> Iterator[Capture]:
        # Files are merged by time since their own start: each device counts from its own zero.
        def keyed(sid, r, order):
            for cap in self._stream(sid, r):
                yield cap.timestamp_usec - r.start_offset_usec, order, cap

        streams = [keyed(sid, r, i) for i, (sid, r) in enumerate(self._readers.items())]
        for _, _, cap in heapq.merge(*streams, key=lambda x: (x[0], x[1])):
            if stop():
                break
            yield cap
            tracker = self._trackers.get(cap.sensor)
            if tracker is not None and cap.depth is not None:
                for frame in tracker.submit(cap.depth, cap.ir, cap.timestamp_usec, block=True):
                    yield Capture(cap.sensor, frame.timestamp_usec, bodies=frame)
        for sid, tracker in self._trackers.items():
            for frame in tracker.finish():
                yield Capture(sid, frame.timestamp_usec, bodies=frame)

    def close(self) -> None:
        for tracker in self._trackers.values():
            tracker.close()
        self._trackers.clear()
        for r in self._opened:
            self.notes += [w for w in r.warnings if w not in self.notes]
            r.close()
        self._opened.clear()
        self._readers.clear()

    def session_info(self) -> dict:
        return {"recordings": [str(p) for p in self.paths],
                "body_tracking": any(s.body_tracking for s in self.sensors)}


def _session_ids(directory: Path) -> dict[str, str]:
    """MKV file name -> sensor id, from a kinfuse session.json in `directory` (if any)."""
    from kinfuse.errors import FormatError
    from kinfuse.io.base import read_json

    try:
        doc = read_json(directory / "session.json")
        return {s["mkv"]: s["id"] for s in doc.get("sensors", []) if s.get("mkv") and s.get("id")}
    except (OSError, ValueError, TypeError, KeyError, AttributeError, FormatError):
        return {}  # not a kinfuse session (or not one we can read): names come from the files


def _sensor_names(paths: list[Path], readers: list[MkvReader]) -> list[str]:
    """Each input's sensor name: its id in the session.json beside it, else the file's stem
    (sensor0.mkv -> sensor0); the serial only when two stems are the same."""
    names = [_session_ids(p.parent).get(p.name) or p.name.split(".", 1)[0] for p in paths]
    if len(set(names)) == len(names):
        return names
    serials = [r.serial for r in readers]
    if all(serials) and len(set(serials)) == len(serials):
        return serials
    return names  # open() names the clash


__all__ = ["PlaybackBackend"]
