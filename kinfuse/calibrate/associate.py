"""Time association of one person across two sensors: which body ids are the same person, and
their joints at common instants.

Body ids are per sensor, so a person's identity across sensors is not given: every pair of tracks
that overlaps in time is a candidate, and a candidate is the same person only if a rigid
transform explains its motion. The seed is the consistently co-visible pair with the most frames
whose pelvis actually moved; every other track pair that agrees with the seed's transform (the
same person re-entering with a new id, or a second person) is added.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from kinfuse.calibrate.bodies import SensorBodies
from kinfuse.calibrate.fit import centre_joints, fit_rigid, residuals_mm
from kinfuse.errors import CalibrationError
from kinfuse.geometry import quat_slerp
from kinfuse.skeleton import Confidence

MAX_GAP_USEC = 50_000  # farther than this from a sample of the other sensor: no interpolation
MIN_PAIR_FRAMES = 15  # a candidate track pair needs half a second together
MIN_FRAMES = 30  # a sensor pair needs one second of co-visible frames in all
MIN_PATH_STD_MM = 200.0  # the pelvis must move: principal std of its path
SEED_RESIDUAL_MM = 80.0  # a candidate's median centre-joint residual under its own fit
AGREE_RESIDUAL_MM = 120.0  # another candidate's median residual under the seed transform


@dataclass
class Correspondence:
    """Joints of the same person seen by `src` and `dst` at common instants (dst's times)."""

    src: str
    dst: str
    t_usec: np.ndarray  # (F,)
    src_mm: np.ndarray  # (F, J, 3)
    dst_mm: np.ndarray  # (F, J, 3)
    src_quat: np.ndarray  # (F, J, 4)
    dst_quat: np.ndarray  # (F, J, 4)
    src_conf: np.ndarray  # (F, J)
    dst_conf: np.ndarray  # (F, J)
    track_pairs: list[tuple[int, int, int]] = field(default_factory=list)  # (src id, dst id, frames)
    seed_transform: np.ndarray | None = None  # dst <- src, from the seed pair

    @property
    def n_frames(self) -> int:
        return len(self.t_usec)

    def joint_weights(self, min_conf: int = Confidence.MEDIUM) -> np.ndarray:
        """(F, J) 1 where both sensors report the joint at `min_conf` or better, else 0."""
        return ((self.src_conf >= min_conf) & (self.dst_conf >= min_conf)).astype(float)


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


@dataclass
class _Candidate:
    src_id: int
    dst_id: int
    t: np.ndarray
    src_pos: np.ndarray
    src_quat: np.ndarray
    src_conf: np.ndarray
    dst_rows: np.ndarray  # indices into dst arrays

    @property
    def n(self) -> int:
        return len(self.t)


def _candidates(src: SensorBodies, dst: SensorBodies, src_ids, dst_ids, max_gap_usec: int,
                centre: np.ndarray) -> list[_Candidate]:
    out = []
    for b in dst_ids:
        drows = dst.track(int(b))
        td = dst.t_usec[drows]
        for a in src_ids:
            srows = src.track(int(a))
            ts = src.t_usec[srows]
            if ts[-1] + max_gap_usec < td[0] or td[-1] + max_gap_usec < ts[0]:
                continue
            valid, pos, quat, conf = interpolate_track(src, srows, td, max_gap_usec)
            good = valid & (
                ((conf[:, centre] >= Confidence.MEDIUM)
                 & (dst.confidence[drows][:, centre] >= Confidence.MEDIUM)).sum(axis=1) >= 3
            )
            if good.sum() < MIN_PAIR_FRAMES:
                continue
            idx = np.arange(drows.start, drows.stop)[good]
            out.append(_Candidate(int(a), int(b), td[good], pos[good], quat[good], conf[good],
                                  idx))
    return out


def path_std_mm(pelvis_mm: np.ndarray) -> float:
    """Principal standard deviation of a pelvis path (how far the person moved)."""
    if len(pelvis_mm) < 2:
        return 0.0
    return float(np.sqrt(np.linalg.eigvalsh(np.cov(pelvis_mm.T))[-1]))


def _quick_fit(src_mm, dst_mm, w):
    T, _ = fit_rigid(src_mm, dst_mm, w, iterations=4)
    r = residuals_mm(T, src_mm, dst_mm)
    return T, float(np.median(r[w > 0])) if (w > 0).any() else np.inf


def associate(src: SensorBodies, dst: SensorBodies, src_body: int | None = None,
              dst_body: int | None = None, max_gap_usec: int = MAX_GAP_USEC,
              min_frames: int = MIN_FRAMES) -> Correspondence:
    """Find the reference person in both sensors and pair their joints at dst's timestamps.

    Raises CalibrationError when no person is seen by both sensors at once, too few frames
    remain, or the person did not move (a degenerate pose set).
    """
    js = dst.joint_set
    if src.joint_set.name != js.name:
        raise CalibrationError(f"sensors {src.sensor} and {dst.sensor} use different joint sets "
                               f"({src.joint_set.name}, {js.name})")
    for s in (src, dst):
        if s.n_rows == 0:
            raise CalibrationError(
                f"sensor {s.sensor}: no bodies in its body stream; record a person walking "
                "through the area both sensors see")
    centre = centre_joints(js)
    src_ids = [src_body] if src_body is not None else src.track_ids()
    dst_ids = [dst_body] if dst_body is not None else dst.track_ids()
    for sid, s in ((src_body, src), (dst_body, dst)):
        if sid is not None and sid not in set(s.track_ids().tolist()):
            raise CalibrationError(f"sensor {s.sensor}: no body with id {sid} "
                                   f"(ids seen: {', '.join(map(str, s.track_ids()[:20]))})")
    cands = _candidates(src, dst, src_ids, dst_ids, max_gap_usec, centre)
    pair = f"sensors {src.sensor} and {dst.sensor}"
    if not cands:
        raise CalibrationError(
            f"{pair}: no person is seen by both at the same time; record one person walking "
            "for 30-40 s through the area both sensors see (check the streams' time offsets)")
    total = sum(c.n for c in cands)
    if total < min_frames:
        raise CalibrationError(
            f"{pair}: only {total} frames with a person seen by both (need {min_frames}); "
            "record longer, 30-40 s of one person walking in the shared area")
    pel = js.pelvis_index
    scored = []
    for c in cands:
        d_pos = dst.positions_mm[c.dst_rows]
        w = ((c.src_conf[:, centre] >= Confidence.MEDIUM)
             & (dst.confidence[c.dst_rows][:, centre] >= Confidence.MEDIUM)).astype(float)
        spread = path_std_mm(d_pos[:, pel])
        T, med = _quick_fit(c.src_pos[:, centre], d_pos[:, centre], w)
        scored.append((c, spread, T, med))
    moving = [s for s in scored if s[1] >= MIN_PATH_STD_MM]
    if not moving:
        best = max(s[1] for s in scored)
        raise CalibrationError(
            f"{pair}: the person seen by both hardly moved (pelvis path spread {best:.0f} mm, "
            f"need {MIN_PATH_STD_MM:.0f}); a person standing still gives a degenerate pose set: "
            "record them walking around the shared area for 30-40 s")
    plausible = [s for s in moving if s[3] <= SEED_RESIDUAL_MM]
    if not plausible:
        best = min(s[3] for s in moving)
        raise CalibrationError(
            f"{pair}: no body seen by both moves rigidly consistent between them (best median "
            f"residual {best:.0f} mm); check that the streams are time-synchronised and that one "
            "person walks alone in the shared area")
    seed, _, T_seed, _ = max(plausible, key=lambda s: (s[0].n, -s[3]))
    chosen = []
    for c, _spread, _T, _med in scored:
        d_pos = dst.positions_mm[c.dst_rows]
        w = ((c.src_conf[:, centre] >= Confidence.MEDIUM)
             & (dst.confidence[c.dst_rows][:, centre] >= Confidence.MEDIUM))
        r = residuals_mm(T_seed, c.src_pos[:, centre], d_pos[:, centre])
        if c is seed or (w.any() and np.median(r[w]) <= AGREE_RESIDUAL_MM):
            chosen.append(c)
    n = sum(c.n for c in chosen)
    if n < min_frames:
        raise CalibrationError(
            f"{pair}: only {n} frames with the person seen by both (need {min_frames}); "
            "record longer, 30-40 s of walking in the shared area")
    rows = np.concatenate([c.dst_rows for c in chosen])
    return Correspondence(
        src=src.sensor, dst=dst.sensor,
        t_usec=np.concatenate([c.t for c in chosen]),
        src_mm=np.concatenate([c.src_pos for c in chosen]),
        dst_mm=dst.positions_mm[rows],
        src_quat=np.concatenate([c.src_quat for c in chosen]),
        dst_quat=dst.quat_wxyz[rows].astype(np.float64),
        src_conf=np.concatenate([c.src_conf for c in chosen]),
        dst_conf=dst.confidence[rows],
        track_pairs=[(c.src_id, c.dst_id, c.n) for c in chosen],
        seed_transform=T_seed,
    )
