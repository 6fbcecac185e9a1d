"""What every body-stream reader shares: stream metadata, frame parsing."""

from __future__ import annotations

from dataclasses import dataclass, field
from itertools import chain
from math import isfinite

import numpy as np

from kinfuse.errors import FormatError
from kinfuse.io.output import Output
from kinfuse.skeleton import BodyFrame, Confidence, JointSet

IDENTITY_QUAT = np.array([1.0, 0.0, 0.0, 0.0])
# Plain ints: IntEnum attribute lookups are measurable on the per-frame path.
_MEDIUM, _HIGH = int(Confidence.MEDIUM), int(Confidence.HIGH)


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

    Joints with NaN or infinite positions (JSON null included) are kept as confidence NONE at
    the origin and counted in `stream.dropped_joints`.
    """
    J = stream.info.joint_set.n_joints
    if not bodies:
        return BodyFrame.empty(J, timestamp_usec, frame_id)
    try:
        frame = _fast_frame(bodies, J, int(timestamp_usec), int(frame_id), positions_scale)
    except Exception:  # noqa: BLE001 - anything odd goes through the checked path below
        frame = None
    if frame is None:
        frame = _checked_frame(stream, bodies, timestamp_usec, frame_id, where, positions_scale)
    pos, quat, conf = frame.positions_mm, frame.quat_wxyz, frame.confidence
    # One sum is much cheaper than isfinite per joint, and is finite iff every value is
    # (barring overflow, which only costs the exact check).
    if not isfinite(pos.sum() + quat.sum()):
        bad = ~np.isfinite(pos).all(axis=2) | ~np.isfinite(quat).all(axis=2)
        if bad.any():
            stream.dropped_joints += int(bad.sum())
            pos[bad] = 0.0
            quat[bad] = IDENTITY_QUAT
            conf[bad] = Confidence.NONE
    return frame


_flat = chain.from_iterable


def _flat_joints(rows: list, J: int, width: int, dtype) -> np.ndarray | None:
    """All bodies' (J, width) nested lists as one (N, J, width) array; None if shapes differ.

    One fromiter over the flattened values is about twice as fast as np.array on nested lists.
    Counting values per field and joints per body catches every wrong joint count; only a
    joint with too many values next to one with too few in the same body would slip through.
    """
    flat = np.fromiter(_flat(_flat(rows)) if width > 1 else _flat(rows), dtype)
    if flat.size != len(rows) * J * width or any(len(r) != J for r in rows):
        return None
    return flat.reshape((len(rows), J, width) if width > 1 else (len(rows), J))


def _fast_frame(bodies, J, timestamp_usec, frame_id, positions_scale) -> BodyFrame | None:
    """The common case, with no per-joint Python work; None means "take the checked path"."""
    n = len(bodies)
    ids = np.array([b["body_id"] for b in bodies], dtype=np.int64)
    pos = _flat_joints([b["joint_positions"] for b in bodies], J, 3, np.float64)
    if pos is None:
        return None
    if positions_scale != 1.0:
        pos *= positions_scale
    first = bodies[0]
    if "joint_orientations" in first:
        quat = _flat_joints([b["joint_orientations"] for b in bodies], J, 4, np.float64)
        if quat is None:
            return None
    else:
        quat = np.broadcast_to(IDENTITY_QUAT, (n, J, 4)).copy()
    if "joint_confidences" in first:
        conf = _flat_joints([b["joint_confidences"] for b in bodies], J, 1, np.uint8)
        if conf is None or conf.max() > _HIGH:
            return None
    else:
        conf = np.full((n, J), _MEDIUM, np.uint8)
    return BodyFrame(timestamp_usec, frame_id, ids, pos, quat, conf)


def _checked_frame(stream, bodies, timestamp_usec, frame_id, where, positions_scale) -> BodyFrame:
    """The reference implementation: slower, exact error messages for every malformed body."""
    J = stream.info.joint_set.n_joints
    path = stream.info.path
    try:
        ids = np.array([b["body_id"] for b in bodies], dtype=np.int64)
        pos = [b["joint_positions"] for b in bodies]
    except (KeyError, TypeError, ValueError, OverflowError) as e:
        raise FormatError(path, where, f"bodies need body_id and joint_positions ({e})") from None
    try:
        pos = np.array(pos, dtype=np.float64)
    except (TypeError, ValueError):  # ragged: say what the shape must be
        raise FormatError(path, where,
                          f"joint_positions must be {J} x [x, y, z] per body") from None
    if pos.shape != (len(bodies), J, 3):
        raise FormatError(path, where,
                          f"joint_positions must be {J} x [x, y, z], got {pos.shape[1:]}")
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
        except (KeyError, ValueError, TypeError, OverflowError):
            raise FormatError(path, where, "joint_confidences missing or ragged") from None
        if conf.shape != (len(bodies), J) or conf.min() < 0 or conf.max() > 3:
            raise FormatError(path, where, f"joint_confidences must be {J} levels 0..3")
        conf = conf.astype(np.uint8)
    else:
        conf = np.full((len(bodies), J), Confidence.MEDIUM, np.uint8)
    return BodyFrame(int(timestamp_usec), int(frame_id), ids, pos, quat, conf)


def frame_to_record(frame: BodyFrame, extra: dict | None = None) -> dict:
    """A BodyFrame as the JSON-ready body-stream record (the offline_processor field names)."""
    # Round and convert the whole frame once; the per-body values are views into these.
    # orjson serialises C-contiguous arrays only; np.round keeps a Fortran input's order
    pos = np.ascontiguousarray(np.round(frame.positions_mm, 2))
    quat = np.ascontiguousarray(np.round(frame.quat_wxyz, 6))
    conf = frame.confidence.astype(np.int64)
    bodies = [
        {
            "body_id": int(body_id),
            "joint_positions": pos[i],
            "joint_orientations": quat[i],
            "joint_confidences": conf[i],
        }
        for i, body_id in enumerate(frame.ids.tolist())
    ]
    record = {"timestamp_usec": int(frame.timestamp_usec), "frame_id": int(frame.frame_id)}
    if extra:
        record.update(extra)
    record["bodies"] = bodies
    return record


def read_json(path):
    """A whole JSON file, with a FormatError naming the file (and byte) when it is missing or bad."""
    import orjson

    path = str(path)
    try:
        with open(path, "rb") as f:
            return orjson.loads(f.read())
    except FileNotFoundError:
        raise FormatError(path, None, "file not found") from None
    except orjson.JSONDecodeError as e:
        raise FormatError(path, f"byte {e.pos}", f"not valid JSON ({e.msg})") from None


# Kept for the writers that import it from here; the implementation is kinfuse.io.output.
AtomicOutput = Output
