"""One sensor's body observations as flat arrays: one row per (frame, body), ready for fitting."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from kinfuse.geometry import quat_slerp
from kinfuse.skeleton import JointSet

MAX_GAP_USEC = 50_000  # farther than this from a sample of the other sensor: no interpolation
# A tracked person's joints span well over a metre standing and over 40 cm curled up (the body
# tracker fits a whole-body model with human bone lengths); a body whose joints all lie within
# a few centimetres (every joint at the sensor's origin, as a broken export writes) is not a
# person, and its zero-length spine would divide by zero in the fits.
MIN_BODY_SPAN_MM = 50.0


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
    non_finite: int = 0  # joints whose position was NaN or infinite (set to NONE confidence)
    degenerate: int = 0  # body samples dropped: joints collapsed to a point (MIN_BODY_SPAN_MM)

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
        P = np.concatenate(pos)[order].astype(np.float64)
        C = np.concatenate(conf)[order].astype(np.uint8)
        # a joint without a finite position is not seen, whatever its confidence says
        bad = ~np.isfinite(P).all(axis=-1)
        C[bad] = 0
        P[bad] = 0.0
        t, body_id = t[order], body_id[order]
        keep = _spread_out(P, ~bad)
        dropped = int(len(keep) - np.count_nonzero(keep))
        if dropped:
            t, body_id, P, q, C = t[keep], body_id[keep], P[keep], q[keep], C[keep]
        out = cls(sensor, joint_set, t, body_id, P, q, C, n_frames, has_q,
                  int(time_offset_usec))
        out.non_finite = int(bad.sum())
        out.degenerate = dropped
        if dropped:
            out.warnings.append(f"sensor {sensor}: dropped {dropped} body samples whose joints "
                                f"all lie within {MIN_BODY_SPAN_MM:g} mm of each other (not a "
                                "person: a broken export?)")
        return out


def _spread_out(P: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """Per body row: whether its finite joints span at least MIN_BODY_SPAN_MM (on some axis). A
    row with no finite joint is kept: it is not a collapsed body but one not seen, which the
    readers of these rows count and refuse as NaN (calibrate/associate.py)."""
    if not len(P):
        return np.ones(0, bool)
    inf = np.where(seen[..., None], P, np.inf).min(axis=1)
    sup = np.where(seen[..., None], P, -np.inf).max(axis=1)
    with np.errstate(invalid="ignore"):  # a row with no finite joint: inf - inf
        span = (sup - inf).max(axis=1)
    return (span >= MIN_BODY_SPAN_MM) | ~seen.any(axis=1)


def interpolate_track(bodies: SensorBodies, rows: slice, t_query: np.ndarray,
                      max_gap_usec: int = MAX_GAP_USEC):
    """One track sampled at `t_query`: positions linearly, orientations by slerp, confidence the
    lower of the two neighbours. Returns (valid (Q,), pos (Q, J, 3), quat (Q, J, 4), conf (Q, J))."""
    t = bodies.t_usec[rows]
    hi = np.clip(np.searchsorted(t, t_query, side="left"), 0, len(t) - 1)
    lo = np.clip(hi - 1, 0, len(t) - 1)
    exact = t[hi] == t_query
    lo = np.where(exact, hi, lo)
    t0, t1 = t[lo], t[hi]
    valid = exact | ((t0 <= t_query) & (t_query <= t1)
                     & (t_query - t0 <= max_gap_usec) & (t1 - t_query <= max_gap_usec))
    span = np.where(t1 > t0, t1 - t0, 1)
    a = np.where(exact, 0.0, (t_query - t0) / span)
    P = bodies.positions_mm[rows]
    Q = bodies.quat_wxyz[rows].astype(np.float64)
    C = bodies.confidence[rows]
    pos = P[lo] + a[:, None, None] * (P[hi] - P[lo])
    quat = quat_slerp(Q[lo], Q[hi], np.broadcast_to(a[:, None], Q[lo].shape[:2]))
    conf = np.minimum(C[lo], C[hi])
    return valid, pos, quat, conf
