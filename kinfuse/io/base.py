"""What every body-stream reader shares: stream metadata, frame parsing."""

from __future__ import annotations

from dataclasses import dataclass, field
from math import isfinite

import numpy as np

from kinfuse.errors import FormatError
from kinfuse.io.output import Output
from kinfuse.io.values import (
    ORIENTATION_LIMIT,
    POSITION_LIMIT_MM,
    as_array,
    as_int,
    as_timestamp,
    check_limit,
)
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
    path = stream.info.path
    timestamp_usec = as_timestamp(timestamp_usec, path, where)
    frame_id = as_int(frame_id, path, where, "frame_id")
    if not isinstance(bodies, list):
        raise FormatError(path, where, "bodies must be a list")
    if not bodies:
        return BodyFrame.empty(J, timestamp_usec, frame_id)
    frame = _strict_frame(path, bodies, J, timestamp_usec, frame_id, where)
    pos, quat, conf = frame.positions_mm, frame.quat_wxyz, frame.confidence
    if positions_scale != 1.0:
        pos *= positions_scale
    check_limit(pos, POSITION_LIMIT_MM, path, where, "joint_positions", " mm")
    check_limit(quat, ORIENTATION_LIMIT, path, where, "joint_orientations")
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


def _strict_frame(path, bodies, J, timestamp_usec, frame_id, where) -> BodyFrame:
    """Every body checked: ids integers, J x 3 / J x 4 / J numbers (no strings or booleans,
    null is NaN), confidences 0..3, optional fields present in all bodies or none."""
    n = len(bodies)
    ids, pos, quat, conf = [], [], [], []
    first = bodies[0] if isinstance(bodies[0], dict) else {}
    has_quat, has_conf = "joint_orientations" in first, "joint_confidences" in first
    for k, b in enumerate(bodies):
        at = f"{where} body {k}"
        if not isinstance(b, dict) or "body_id" not in b or "joint_positions" not in b:
            raise FormatError(path, at, "bodies need body_id and joint_positions")
        ids.append(as_int(b["body_id"], path, at, "body_id"))
        pos.append(as_array(b["joint_positions"], (J, 3), path, at, "joint_positions"))
        if has_quat:
            quat.append(as_array(b.get("joint_orientations"), (J, 4), path, at,
                                 "joint_orientations"))
        if has_conf:
            c = as_array(b.get("joint_confidences"), (J,), path, at, "joint_confidences",
                         np.int64)
            if c.min() < 0 or c.max() > 3:
                raise FormatError(path, at, f"joint_confidences must be {J} levels 0..3")
            conf.append(c)
    positions = np.array(pos, np.float64).reshape(n, J, 3)
    orientations = (np.array(quat, np.float64).reshape(n, J, 4) if has_quat
                    else np.broadcast_to(IDENTITY_QUAT, (n, J, 4)).copy())
    confidence = (np.array(conf).astype(np.uint8).reshape(n, J) if has_conf
                  else np.full((n, J), Confidence.MEDIUM, np.uint8))
    return BodyFrame(timestamp_usec, frame_id, np.array(ids, np.int64), positions, orientations,
                     confidence)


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


# Whole-file documents (extrinsics, areas, session.json, measured poses) are small: a rig's
# extrinsics are a few kB. A limit makes `-e /dev/zero` (or a multi-GB file given by mistake) one
# line at once instead of memory growing until the kernel kills the process. docs/robustness.md.
MAX_DOC_BYTES = 16 << 20


def read_bounded(path, max_bytes: int = MAX_DOC_BYTES, what: str = "document") -> bytes:
    """A whole file of at most `max_bytes` (a FormatError naming the file beyond: not read
    further), with one-line errors for a missing file, a directory or an unreadable one."""
    path = str(path)
    try:
        with open(path, "rb") as f:
            data = f.read(max_bytes + 1)
    except FileNotFoundError:
        raise FormatError(path, None, "file not found") from None
    except IsADirectoryError:
        raise FormatError(path, None, "is a directory, expected a file") from None
    except PermissionError:
        raise FormatError(path, None, "cannot be read (permission denied)") from None
    except OSError as e:
        raise FormatError(path, None, f"cannot be read ({e.strerror or type(e).__name__})") from None
    if len(data) > max_bytes:
        raise FormatError(path, None, f"is larger than {max_bytes >> 20} MiB: too large for a {what} "
                          "(see docs/robustness.md)")
    return data


def read_json(path, max_bytes: int = MAX_DOC_BYTES, what: str = "JSON document"):
    """A whole JSON file (at most `max_bytes`), with a FormatError naming the file (and byte)
    when it is missing, too large or bad."""
    import orjson

    path = str(path)
    data = read_bounded(path, max_bytes, what)
    try:
        return orjson.loads(data)
    except orjson.JSONDecodeError as e:
        raise FormatError(path, f"byte {e.pos}", f"not valid JSON ({e.msg})") from None


def bounded_lines(file, path: str, max_bytes: int, first: int = 1):
    """(line number, line) of a binary file, each line at most `max_bytes` (a FormatError naming
    the line beyond it: an endless line is not read into memory)."""
    readline = file.readline
    lineno = first
    while line := readline(max_bytes + 1):
        if len(line) > max_bytes and not line.endswith(b"\n"):
            raise FormatError(path, f"line {lineno}", f"longer than {max_bytes} bytes")
        yield lineno, line
        lineno += 1


# Kept for the writers that import it from here; the implementation is kinfuse.io.output.
AtomicOutput = Output
