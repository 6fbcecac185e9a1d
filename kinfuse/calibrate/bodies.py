"""One sensor's body observations as flat arrays: one row per (frame, body), ready for fitting."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from kinfuse.skeleton import BodyFrame, JointSet


@dataclass
class SensorBodies:
    """Every body a sensor reported, one row per (frame, body), sorted by (body id, time).

    t_usec is on the common clock (device time plus the stream's time offset).
    """

    sensor: str
    joint_set: JointSet
    t_usec: np.ndarray  # (R,) int64
    body_id: np.ndarray  # (R,) int64
    positions_mm: np.ndarray  # (R, J, 3) float64, depth camera frame
    quat_wxyz: np.ndarray  # (R, J, 4) float32
    confidence: np.ndarray  # (R, J) uint8
    frames: int = 0  # frames read, with or without bodies
    has_orientations: bool = True
    time_offset_usec: int = 0
    warnings: list = field(default_factory=list)

    @property
    def n_rows(self) -> int:
        return len(self.t_usec)

    def track_ids(self) -> np.ndarray:
        return np.unique(self.body_id)

    def track(self, body_id: int) -> slice:
        """Rows of one body id (contiguous because rows are sorted by id, then time)."""
        lo, hi = np.searchsorted(self.body_id, [body_id, body_id + 1])
        return slice(int(lo), int(hi))

    @classmethod
    def from_frames(cls, sensor: str, joint_set: JointSet, frames, time_offset_usec: int = 0,
                    ) -> SensorBodies:
        """Collect BodyFrames (any iterable) into arrays."""
        ts, ids, pos, quat, conf = [], [], [], [], []
        n_frames = 0
        for f in frames:
            n_frames += 1
            if not f.n_bodies:
                continue
            ts.append(np.full(f.n_bodies, f.timestamp_usec, np.int64))
            ids.append(f.ids)
            pos.append(f.positions_mm)
            quat.append(f.quat_wxyz.astype(np.float32))
            conf.append(f.confidence)
        J = joint_set.n_joints
        if not ts:
            return cls(sensor, joint_set, np.zeros(0, np.int64), np.zeros(0, np.int64),
                       np.zeros((0, J, 3)), np.zeros((0, J, 4), np.float32),
                       np.zeros((0, J), np.uint8), n_frames, False, int(time_offset_usec))
        t = np.concatenate(ts) + int(time_offset_usec)
        body_id = np.concatenate(ids).astype(np.int64)
        order = np.lexsort((t, body_id))
        q = np.concatenate(quat)[order]
        # Readers fill missing orientations with the identity: then there is nothing to average.
        has_q = not np.allclose(q[..., 0], 1.0)
        return cls(sensor, joint_set, t[order], body_id[order], np.concatenate(pos)[order], q,
                   np.concatenate(conf)[order], n_frames, has_q, int(time_offset_usec))


def frames_of(bodies: SensorBodies, t_usec: int) -> BodyFrame:
    """The bodies at one exact timestamp as a BodyFrame (for tests and plots)."""
    m = bodies.t_usec == t_usec
    return BodyFrame(int(t_usec), 0, bodies.body_id[m], bodies.positions_mm[m],
                     bodies.quat_wxyz[m].astype(float), bodies.confidence[m])
