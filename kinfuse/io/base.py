"""What every body-stream reader shares: stream metadata, frame parsing, atomic output files."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kinfuse.errors import FormatError
from kinfuse.skeleton import BodyFrame, Confidence, JointSet

IDENTITY_QUAT = np.array([1.0, 0.0, 0.0, 0.0])


@dataclass
class StreamInfo:
    """Metadata of one sensor's body stream."""

    path: str
    format: str  # bodies_jsonl | k4abt_json | ntu | mcap
    sensor: str
    joint_set: JointSet
    frame: str = "depth_camera"
    time_offset_usec: int = 0
    has_timestamps: bool = True
    rate_hz: float = 30.0  # used only when has_timestamps is False
    extra: dict = field(default_factory=dict)


class BodyStream:
    """A context manager that iterates a sensor's BodyFrames lazily; readers subclass it.

    `warnings` collects what the reader recovered from (truncation, dropped NaN joints); readers
    never print.
    """

    info: StreamInfo

    def __init__(self):
        self.warnings: list[str] = []
        self.dropped_joints = 0
        self.frames_read = 0

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self):
        pass

    def __iter__(self):
        raise NotImplementedError

    def finish_warnings(self):
        if self.dropped_joints:
            self.warnings.append(
                f"{self.info.path}: dropped {self.dropped_joints} NaN or infinite joints"
            )


def frame_from_bodies(
    stream: BodyStream, bodies: list, timestamp_usec: int, frame_id: int, where: str,
    positions_scale: float = 1.0,
) -> BodyFrame:
    """Build a BodyFrame from offline_processor-style body dicts, validating shapes.

    Joints with NaN or infinite positions are kept as confidence NONE at the origin and counted
    in `stream.dropped_joints`.
    """
    J = stream.info.joint_set.n_joints
    path = stream.info.path
    if not bodies:
        return BodyFrame.empty(J, timestamp_usec, frame_id)
    try:
        ids = np.array([b["body_id"] for b in bodies], dtype=np.int64)
        pos = np.array([b["joint_positions"] for b in bodies], dtype=np.float64)
    except (KeyError, TypeError, ValueError) as e:
        raise FormatError(path, where, f"bodies need body_id and joint_positions ({e})") from None
    if pos.shape != (len(bodies), J, 3):
        raise FormatError(path, where, f"joint_positions must be {J} x [x, y, z], got {pos.shape[1:]}")
    if positions_scale != 1.0:
        pos *= positions_scale
    first = bodies[0]
    if "joint_orientations" in first:
        try:
            quat = np.array([b["joint_orientations"] for b in bodies], dtype=np.float64)
        except (KeyError, ValueError, TypeError):
            raise FormatError(path, where, "joint_orientations missing or ragged") from None
        if quat.shape != (len(bodies), J, 4):
            raise FormatError(path, where, f"joint_orientations must be {J} x [w, x, y, z]")
    else:
        quat = np.broadcast_to(IDENTITY_QUAT, (len(bodies), J, 4)).copy()
    if "joint_confidences" in first:
        try:
            conf = np.array([b["joint_confidences"] for b in bodies], dtype=np.int64)
        except (KeyError, ValueError, TypeError):
            raise FormatError(path, where, "joint_confidences missing or ragged") from None
        if conf.shape != (len(bodies), J) or conf.min() < 0 or conf.max() > 3:
            raise FormatError(path, where, f"joint_confidences must be {J} levels 0..3")
        conf = conf.astype(np.uint8)
    else:
        conf = np.full((len(bodies), J), Confidence.MEDIUM, np.uint8)
    bad = ~np.isfinite(pos).all(axis=2) | ~np.isfinite(quat).all(axis=2)
    if bad.any():
        stream.dropped_joints += int(bad.sum())
        pos[bad] = 0.0
        quat[bad] = IDENTITY_QUAT
        conf[bad] = Confidence.NONE
    return BodyFrame(int(timestamp_usec), int(frame_id), ids, pos, quat, conf)


def frame_to_record(frame: BodyFrame, extra: dict | None = None) -> dict:
    """A BodyFrame as the JSON-ready body-stream record (the offline_processor field names)."""
    bodies = [
        {
            "body_id": int(frame.ids[i]),
            "joint_positions": np.round(frame.positions_mm[i], 2),
            "joint_orientations": np.round(frame.quat_wxyz[i], 6),
            "joint_confidences": frame.confidence[i].astype(np.int64),
        }
        for i in range(frame.n_bodies)
    ]
    record = {"timestamp_usec": int(frame.timestamp_usec), "frame_id": int(frame.frame_id)}
    if extra:
        record.update(extra)
    record["bodies"] = bodies
    return record


class AtomicOutput:
    """Write to `<path>.partial`, rename to `path` only when closed without error.

    An interrupted or failed run leaves the `.partial` file (nothing is lost) but never a file
    that looks complete. `path` of "-" writes to stdout directly.
    """

    def __init__(self, path, mode: str = "wb"):
        self.path = str(path)
        self.stdout = self.path == "-"
        if self.stdout:
            import sys

            self.tmp_path = None
            self.file = sys.stdout.buffer if "b" in mode else sys.stdout
        else:
            Path(self.path).parent.mkdir(parents=True, exist_ok=True)
            self.tmp_path = self.path + ".partial"
            self.file = open(self.tmp_path, mode)

    def __enter__(self):
        return self.file

    def commit(self):
        if self.stdout:
            self.file.flush()
            return
        if not self.file.closed:
            self.file.close()
            os.replace(self.tmp_path, self.path)

    def abandon(self):
        if not self.stdout and not self.file.closed:
            self.file.close()

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.commit()
        else:
            self.abandon()
