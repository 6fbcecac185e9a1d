"""NTU RGB+D `.skeleton` files (Kinect v2, 25 joints) as a BodyStream.

Layout (whitespace-separated text): the frame count; per frame the body count; per body one
line of 10 values (bodyID clipedEdges handLeftConfidence handLeftState handRightConfidence
handRightState isResticted leanX leanY trackingState), the joint count (25), and per joint
one line of 12 values (x y z depthX depthY colorX colorY orientationW orientationX
orientationY orientationZ trackingState).

Conversions, so that NTU streams look like every other body stream:
- Kinect v2 camera space (x to the sensor's left, y up, z forward, metres) becomes the
  depth-camera convention used everywhere else (x right, y down, z forward, mm): a rotation
  of 180 degrees about z, applied to positions and orientations. Left/right joint labels are
  anatomical and unchanged.
- Joint tracking state 2 tracked / 1 inferred / 0 not tracked -> MEDIUM / LOW / NONE.
  All-zero orientations (the end joints) become identity (not rotated).
- There are no timestamps: StreamInfo.has_timestamps is False, rate_hz 30, and frame i gets
  timestamp_usec = i * 33333 and frame_id = i.
- bodyID is a 64-bit Kinect tracking id; bodies get small ids 0, 1, 2 ... in order of first
  appearance, and info.extra["tracking_ids"] maps them back to the originals.
"""

from __future__ import annotations

from collections.abc import Iterator
from itertools import islice
from pathlib import Path

import numpy as np

from kinfuse.errors import FormatError
from kinfuse.geometry import quat_multiply
from kinfuse.io.base import BodyStream, StreamInfo
from kinfuse.io.values import ORIENTATION_LIMIT, POSITION_LIMIT_MM, check_limit
from kinfuse.skeleton import KINECT_V2_25, BodyFrame

FRAME_USEC = 33_333  # 30 Hz, the Kinect v2 frame rate
_J = KINECT_V2_25.n_joints
_BODY_VALUES = 10
_JOINT_VALUES = 12
# Kinect v2 camera space -> depth-camera convention: 180 degrees about z.
_AXES = np.array([-1000.0, -1000.0, 1000.0])  # and metres -> mm
_ROT_Z180 = np.array([0.0, 0.0, 0.0, 1.0])
_IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])


class _Truncated(Exception):
    """The file ended inside a frame."""


def _stem(path: str) -> str:
    return Path(path).name.split(".", 1)[0]


class NtuReader(BodyStream):
    """Stream the frames of one NTU RGB+D `.skeleton` file; a context manager.

    A file that ends early (inside a frame or before the declared frame count) yields the
    complete frames with a warning that counts the frames lost.
    """

    def __init__(self, path, sensor: str | None = None):
        super().__init__()
        self.path = str(path)
        try:
            self.file = open(self.path, "rb")
        except FileNotFoundError:
            raise FormatError(self.path, None, "file not found") from None
        self.lineno = 0
        try:
            self.n_frames = self._count("frame count")
        except _Truncated:
            self.close()
            raise FormatError(self.path, "line 1",
                              "empty file, expected an NTU frame count") from None
        except BaseException:
            self.close()
            raise
        self.tracking_ids: dict[int, int] = {}  # small id -> Kinect tracking id
        self._small_ids: dict[int, int] = {}
        self.info = StreamInfo(
            path=self.path,
            format="ntu",
            sensor=sensor or _stem(self.path),
            joint_set=KINECT_V2_25,
            has_timestamps=False,
            rate_hz=30.0,
            extra={"n_frames": self.n_frames, "tracking_ids": self.tracking_ids,
                   "axes": "Kinect v2 camera space rotated 180 deg about z (x right, y down)"},
        )

    def close(self):
        self.file.close()

    def _line(self) -> bytes:
        line = self.file.readline()
        if not line:
            raise _Truncated
        self.lineno += 1
        return line

    def _count(self, what: str) -> int:
        line = self._line()
        try:
            return int(line)
        except ValueError:
            if not line.endswith(b"\n"):
                raise _Truncated from None
            raise FormatError(self.path, f"line {self.lineno}", f"expected the {what} "
                              f"(an integer), got {line.strip()[:40]!r}") from None

    def _body(self) -> tuple[int, np.ndarray]:
        """One body: (tracking id, (25, 12) joint values)."""
        line = self._line()
        values = line.split()
        if len(values) != _BODY_VALUES:
            if not line.endswith(b"\n"):
                raise _Truncated
            raise FormatError(self.path, f"line {self.lineno}",
                              f"expected a body line of {_BODY_VALUES} values "
                              f"(bodyID ... trackingState), got {len(values)}")
        try:
            tracking_id = int(values[0])
        except ValueError:
            raise FormatError(self.path, f"line {self.lineno}",
                              f"bodyID must be an integer, got {values[0][:30]!r}") from None
        n_joints = self._count("joint count")
        if n_joints != _J:
            raise FormatError(self.path, f"line {self.lineno}",
                              f"expected {_J} joints (Kinect v2), got {n_joints}")
        first = self.lineno + 1
        lines = list(islice(self.file, _J))
        self.lineno += len(lines)
        counts = list(map(len, map(bytes.split, lines)))
        if len(lines) < _J or (counts[-1] != _JOINT_VALUES and not lines[-1].endswith(b"\n")):
            raise _Truncated
        if counts.count(_JOINT_VALUES) != _J:
            bad = next(i for i, c in enumerate(counts) if c != _JOINT_VALUES)
            raise FormatError(self.path, f"line {first + bad}",
                              f"expected {_JOINT_VALUES} joint values (x y z depthX depthY colorX "
                              f"colorY orientationW..Z trackingState), got {counts[bad]}")
        try:
            joints = np.array(b" ".join(lines).split(), dtype=np.float64).reshape(_J, _JOINT_VALUES)
        except ValueError:
            raise FormatError(self.path, f"lines {first}-{first + _J - 1}",
                              "joint values must be numbers") from None
        return tracking_id, joints

    def _frame(self, index: int) -> BodyFrame:
        n_bodies = self._count("body count")
        if n_bodies < 0:
            raise FormatError(self.path, f"line {self.lineno}", "body count must be >= 0")
        where = f"line {self.lineno}"
        bodies = [self._body() for _ in range(n_bodies)]
        ts = index * FRAME_USEC
        if not bodies:
            return BodyFrame.empty(_J, ts, index)
        ids = np.array([self._small_id(t) for t, _ in bodies], dtype=np.int64)
        joints = np.stack([j for _, j in bodies])  # (N, 25, 12)
        # NaN or infinite joints are dropped (counted), before any arithmetic sees them
        bad = ~np.isfinite(joints[..., 0:3]).all(axis=2) | ~np.isfinite(joints[..., 7:11]).all(axis=2)
        if bad.any():
            self.dropped_joints += int(bad.sum())
            joints[bad, 0:3] = 0.0
            joints[bad, 7:11] = 0.0  # all-zero: identity, as for the end joints
        check_limit(joints[..., 0:3], POSITION_LIMIT_MM / 1000, self.path, where,
                    "joint positions", " m")
        check_limit(joints[..., 7:11], ORIENTATION_LIMIT, self.path, where, "joint orientations")
        pos = joints[..., 0:3] * _AXES
        quat = joints[..., 7:11]
        norm = np.linalg.norm(quat, axis=-1, keepdims=True)
        # Rotate the reported orientations; missing ones stay identity, as in other streams.
        quat = np.where(norm > 0, quat_multiply(_ROT_Z180, quat / np.where(norm > 0, norm, 1)),
                        _IDENTITY)
        state = joints[..., 11]
        if not np.isin(state, (0, 1, 2)).all():
            raise FormatError(self.path, where, "joint trackingState must be 0, 1 or 2")
        conf = state.astype(np.uint8)  # 0 / 1 / 2 are exactly NONE / LOW / MEDIUM
        conf[bad] = 0
        return BodyFrame(ts, index, ids, pos, quat, conf)

    def _small_id(self, tracking_id: int) -> int:
        small = self._small_ids.get(tracking_id)
        if small is None:
            small = self._small_ids[tracking_id] = len(self._small_ids)
            self.tracking_ids[small] = tracking_id
        return small

    def __iter__(self) -> Iterator[BodyFrame]:
        for index in range(self.n_frames):
            try:
                frame = self._frame(index)
            except _Truncated:
                lost = self.n_frames - index
                self.warnings.append(
                    f"{self.path}:line {self.lineno}: file ends in frame {index} of "
                    f"{self.n_frames}: {lost} frame{'s' if lost > 1 else ''} lost")
                break
            self.frames_read += 1
            yield frame
        else:
            rest = self.file.readline()
            while rest and not rest.strip():
                self.lineno += 1
                rest = self.file.readline()
            if rest:
                raise FormatError(self.path, f"line {self.lineno + 1}",
                                  f"unexpected data after the {self.n_frames} declared frames")
        self.finish_warnings()
