"""Time association of one person across two sensors: which body ids are the same person, and
their joints at common instants.

Body ids are per sensor, so a person's identity across sensors is not given: every pair of tracks
that overlaps in time is a candidate, and a candidate is the same person only if a rigid
transform explains its motion. The reference person is the consistently co-visible pair with the
most frames; other track pairs are added only when they are that person under another id (a
re-entry: never at the same time as a chosen track) and agree with the seed's transform. Whether
the person moved does not matter: 32 joints of a body span a volume (see skeleton.conditioning).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from kinfuse.calibrate.bodies import MAX_GAP_USEC, SensorBodies, interpolate_track
from kinfuse.calibrate.conditioning import check_spread, joint_spread_mm
from kinfuse.calibrate.diagnose import diagnose, explain
from kinfuse.calibrate.fit import centre_joints, fit_rigid, residuals_mm
from kinfuse.errors import CalibrationInputError
from kinfuse.skeleton import Confidence

MIN_PAIR_FRAMES = 15  # a candidate track pair needs half a second together
MIN_FRAMES = 30  # a sensor pair needs one second of co-visible frames in all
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


def _same_person(c: _Candidate, chosen: list[_Candidate]) -> bool:
    """Whether `c` can be the chosen person under another id: a re-entry, never at the same
    time as a chosen track pair (one person is one track per sensor at a time; a pair that
    overlaps a chosen one in time is another person, or the same track paired twice)."""
    return all(min(c.t[-1], o.t[-1]) < max(c.t[0], o.t[0]) for o in chosen)


def _person(seed, scored, dst: SensorBodies, centre: np.ndarray) -> list[_Candidate]:
    """The seed's track pair and every other that is the same person under other ids: never at
    the same time as a chosen one, and moving as the seed's transform says."""
    c0, T_seed, _ = seed
    chosen = [c0]
    for c, _T, _med in sorted(scored, key=lambda s: -s[0].n):
        if c is c0 or not _same_person(c, chosen):
            continue
        d_pos = dst.positions_mm[c.dst_rows]
        w = ((c.src_conf[:, centre] >= Confidence.MEDIUM)
             & (dst.confidence[c.dst_rows][:, centre] >= Confidence.MEDIUM))
        r = residuals_mm(T_seed, c.src_pos[:, centre], d_pos[:, centre])
        if w.any() and np.median(r[w]) <= AGREE_RESIDUAL_MM:
            chosen.append(c)
    return chosen


def _frozen_tracks(b: SensorBodies) -> list[int]:
    """Tracks of 10 or more samples whose joints never change: a live tracker's noise is ~10 mm
    (DESIGN.md), so identical positions over a third of a second are a repeated frame."""
    out = []
    for i in b.track_ids():
        rows = b.track(int(i))
        P = b.positions_mm[rows]
        if len(P) >= 10 and np.ptp(P, axis=0).max() < 1e-3:
            out.append(int(i))
    return out


def _span(b: SensorBodies) -> str:
    """When a sensor saw bodies, in seconds of the common clock."""
    return f"{b.sensor} has bodies {b.t_usec.min() / 1e6:.1f}-{b.t_usec.max() / 1e6:.1f} s"


def _quick_fit(src_mm, dst_mm, w):
    T, _ = fit_rigid(src_mm, dst_mm, w, iterations=4)
    r = residuals_mm(T, src_mm, dst_mm)
    return T, float(np.median(r[w > 0])) if (w > 0).any() else np.inf


def associate(src: SensorBodies, dst: SensorBodies, src_body: int | None = None,
              dst_body: int | None = None, max_gap_usec: int = MAX_GAP_USEC,
              min_frames: int = MIN_FRAMES) -> Correspondence:
    """Find the reference person in both sensors and pair their joints at dst's timestamps.

    Raises CalibrationInputError when no person is seen by both sensors at once, too few frames
    remain, or no pair fits rigidly (then saying whether a time offset, mirrored streams or two
    different people explain it).
    """
    js = dst.joint_set
    if src.joint_set.name != js.name:
        raise CalibrationInputError(f"sensors {src.sensor} and {dst.sensor} use different joint "
                                    f"sets ({src.joint_set.name}, {js.name})")
    for s in (src, dst):
        if s.n_rows == 0 and s.degenerate:
            raise CalibrationInputError(
                f"sensor {s.sensor}: every one of its {s.degenerate} body samples has all its "
                "joints within a few cm of each other: not a person (a broken export?); "
                "re-export the stream from the body tracker's output")
        if s.n_rows == 0:
            raise CalibrationInputError(
                f"sensor {s.sensor}: no bodies in its body stream; record one person in the "
                "area both sensors see (2 s standing is enough)")
        if s.non_finite == s.n_rows * js.n_joints:
            raise CalibrationInputError(
                f"sensor {s.sensor}: every joint position of its {s.n_rows} body samples is NaN "
                "or infinite; re-export the stream from the body tracker's output")
        if not (s.confidence >= Confidence.MEDIUM).any():
            raise CalibrationInputError(
                f"sensor {s.sensor}: every joint of its {s.n_rows} body samples is NONE or LOW "
                "confidence: nothing to calibrate on; re-run body tracking on that recording")
        frozen = _frozen_tracks(s)
        if len(frozen) == len(s.track_ids()):
            raise CalibrationInputError(
                f"sensor {s.sensor}: its bodies never move (body {frozen[0]} reports the same "
                "joint positions in every frame): the tracker or the writer repeated one frame; "
                "re-record or re-export that stream")
    centre = centre_joints(js)
    src_ids = [src_body] if src_body is not None else src.track_ids()
    dst_ids = [dst_body] if dst_body is not None else dst.track_ids()
    for sid, s in ((src_body, src), (dst_body, dst)):
        if sid is not None and sid not in set(s.track_ids().tolist()):
            raise CalibrationInputError(f"sensor {s.sensor}: no body with id {sid} "
                                   f"(ids seen: {', '.join(map(str, s.track_ids()[:20]))})")
    cands = _candidates(src, dst, src_ids, dst_ids, max_gap_usec, centre)
    pair = f"sensors {src.sensor} and {dst.sensor}"
    if not cands:
        raise CalibrationInputError(
            f"{pair}: no person is seen by both at the same time ({_span(src)}, {_span(dst)}); "
            "record one person where both sensors see them, or fix the streams' clocks "
            "(--time-offset SENSOR=USEC)")
    total = sum(c.n for c in cands)
    if total < min_frames:
        raise CalibrationInputError(
            f"{pair}: only {total} frames with a person seen by both (need {min_frames}); "
            "record longer: 2 s or more of one person in the shared area")
    scored = []
    for c in cands:
        d_pos = dst.positions_mm[c.dst_rows]
        w = ((c.src_conf[:, centre] >= Confidence.MEDIUM)
             & (dst.confidence[c.dst_rows][:, centre] >= Confidence.MEDIUM)).astype(float)
        T, med = _quick_fit(c.src_pos[:, centre], d_pos[:, centre], w)
        scored.append((c, T, med))
    plausible = [s for s in scored if s[2] <= SEED_RESIDUAL_MM]
    if not plausible:  # say why: joints on a line, a time offset, mirrored streams, two people
        c, _T, _med = max(scored, key=lambda s: s[0].n)
        for b, pos, conf in ((src, c.src_pos, c.src_conf),
                             (dst, dst.positions_mm[c.dst_rows], dst.confidence[c.dst_rows])):
            check_spread(*joint_spread_mm(pos, conf >= Confidence.MEDIUM), pair, b.sensor)
        m = diagnose(src, src.track(c.src_id), dst, dst.track(c.dst_id))
        raise CalibrationInputError(explain(m, pair, src))
    # the reference person: the one co-visible the longest (its re-entries under new ids
    # counted), not the one that moved most; ties go to the better fit
    groups = [_person(s, scored, dst, centre) for s in plausible]
    k = max(range(len(groups)), key=lambda i: (sum(c.n for c in groups[i]), -plausible[i][2]))
    seed, T_seed, _ = plausible[k]
    chosen = groups[k]
    # a time offset can leave the centre joints plausible (a person exercising in place): test
    # the seed at its best lags whatever its residual
    m = diagnose(src, src.track(seed.src_id), dst, dst.track(seed.dst_id), mirror=False)
    if m.offset:
        raise CalibrationInputError(explain(m, pair, src))
    n = sum(c.n for c in chosen)
    if n < min_frames:
        raise CalibrationInputError(
            f"{pair}: only {n} frames with the person seen by both (need {min_frames}); "
            "record longer: 2 s or more of one person in the shared area")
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
