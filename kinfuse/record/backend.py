"""The interface every capture source implements: live devices, MKV playback, the simulator.

A backend describes its sensors up front and then yields Captures in time order; the session
writer turns them into `<sensor>.mkv` + `<sensor>.bodies.jsonl`. Side outputs (the simulator's
ground truth) are written by `finish`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kinfuse.skeleton import K4ABT32, BodyFrame, JointSet


@dataclass
class SensorSpec:
    """One sensor of a session: identity, modes, sync role and factory calibration."""

    id: str
    serial: str
    calibration_json: bytes
    depth_mode: str = "NFOV_UNBINNED"
    color_mode: str = "OFF"
    fps: int = 30
    wired_sync_mode: str = "STANDALONE"  # MASTER | SUBORDINATE | STANDALONE
    subordinate_delay_usec: int = 0
    depth_delay_usec: int = 0
    start_offset_usec: int = 0  # device time of the first capture
    body_tracking: bool = True
    joint_set: JointSet = K4ABT32


@dataclass
class Capture:
    """What one sensor delivered at one instant. Any part may be None when not captured."""

    sensor: str
    timestamp_usec: int  # device time
    depth: np.ndarray | None = None  # (H, W) uint16 mm
    ir: np.ndarray | None = None  # (H, W) uint16
    bodies: BodyFrame | None = None
    imu: np.ndarray | None = None  # (K, 8): acc_ts_ns, acc xyz m/s^2, gyro_ts_ns, gyro xyz rad/s
    dropped: int = 0  # frames the device dropped just before this one


class Backend:
    """Base class: a context manager with `sensors` and `captures(stop)`."""

    name = "backend"
    sensors: list[SensorSpec]
    length_s: float | None = None  # device time it will deliver, when known (after open)

    def __enter__(self):
        try:
            self.open()
        except BaseException:
            self.close()  # a half-opened rig (one device of three) is released
            raise
        return self

    def __exit__(self, *exc):
        self.close()

    def open(self) -> None:
        """Acquire devices or files; called on entering the context."""

    def close(self) -> None:
        pass

    def captures(self, stop: Callable[[], bool]) -> Iterator[Capture]:
        """Yield captures until exhausted or `stop()` returns True."""
        raise NotImplementedError

    def session_info(self) -> dict:
        """Extra keys for session.json (scene, seed, ...)."""
        return {}

    def finish(self, session_dir: Path) -> dict:
        """Write side outputs next to the session; return paths for session.json (e.g. truth)."""
        return {}


@dataclass
class SessionSummary:
    """What a finished recording holds, per sensor."""

    session_dir: Path
    sensors: dict[str, dict] = field(default_factory=dict)
    truth: dict = field(default_factory=dict)
    interrupted: bool = False
    notes: list[str] = field(default_factory=list)  # what the backend could not do, e.g. no body tracking
