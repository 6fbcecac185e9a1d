"""Self-checks a result must pass before it is written: held-out agreement and plausible poses.

Held out: the pair is fitted again on the first and on the second half of the time; the two
must agree. On real recordings skeleton fits of different 40-50 s sets of one rig agreed to
0.61 deg / 22.7 mm rms, while the old skeleton-average was 329 mm off on held-out sets: a fit
whose halves disagree by several times the first is not a calibration (a sensor bumped during
the recording, two people mixed, a method that does not converge), and it is refused.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from kinfuse.errors import CalibrationError
from kinfuse.geometry import transform_error

REFUSE_DEG, REFUSE_MM = 3.0, 150.0  # halves apart by more: refused (exit 1)
WARN_DEG, WARN_MM = 1.5, 60.0  # ... by more than this: written, with a warning
MIN_HALF_FRAMES = 30


def _half(corr, keep: np.ndarray):
    """A Correspondence restricted to frames `keep` (track bookkeeping dropped: the halves'
    uncertainty is not used)."""
    return replace(corr, t_usec=corr.t_usec[keep], src_mm=corr.src_mm[keep],
                   dst_mm=corr.dst_mm[keep], src_quat=corr.src_quat[keep],
                   dst_quat=corr.dst_quat[keep], src_conf=corr.src_conf[keep],
                   dst_conf=corr.dst_conf[keep], track_pairs=[])


def halves_disagreement(corr, estimator, joint_set) -> tuple[float, float] | None:
    """(rotation deg, translation mm) between the fits on the two halves of the time, or None
    when a half is too short or cannot be fitted on its own."""
    t_mid = np.median(corr.t_usec)
    first = corr.t_usec < t_mid
    if min(first.sum(), (~first).sum()) < MIN_HALF_FRAMES:
        return None
    try:
        a = estimator(_half(corr, first), joint_set)
        b = estimator(_half(corr, ~first), joint_set)
    except CalibrationError:
        return None
    return transform_error(a.T, b.T)


def check_halves(corr, est, estimator, joint_set) -> list[str]:
    """Refuse (CalibrationError) a pair whose halves disagree implausibly; warnings for a
    disagreement worth knowing. Records the figures in est.info["halves_rot_deg/_mm"]."""
    d = halves_disagreement(corr, estimator, joint_set)
    pair = f"sensors {corr.src} and {corr.dst}"
    if d is None:
        return [f"{pair}: too short to check on held-out halves"]
    rot, trans = d
    est.info["halves_rot_deg"], est.info["halves_trans_mm"] = round(rot, 3), round(trans, 1)
    if rot > REFUSE_DEG or trans > REFUSE_MM:
        other = "record again" if est.method == "skeleton" else "try --method skeleton"
        raise CalibrationError(
            f"{pair}: {est.method} is not reproducible: its fits on the first and the second "
            f"half of the time are {rot:.2f} deg / {trans:.0f} mm apart (refused above "
            f"{REFUSE_DEG:.0f} deg / {REFUSE_MM:.0f} mm); did a sensor move during the "
            f"recording? If not, {other}")
    if rot > WARN_DEG or trans > WARN_MM:
        return [f"{pair}: the halves of the time give poses {rot:.2f} deg / {trans:.0f} mm "
                "apart: check the result before use"]
    return []


def check_loops(loop_closure: list[dict]) -> list[str]:
    """The pose graph's redundant pairs against the tree: refused or warned like the halves."""
    out = []
    for e in loop_closure:
        what = (f"sensors {e['src']} and {e['dst']}: their own estimate and the chain through "
                f"the other sensors are {e['rot_deg']:.2f} deg / {e['trans_mm']:.0f} mm apart")
        if e["rot_deg"] > REFUSE_DEG or e["trans_mm"] > REFUSE_MM:
            raise CalibrationError(f"{what} (refused above {REFUSE_DEG:.0f} deg / "
                                   f"{REFUSE_MM:.0f} mm): one of the pairs is wrong")
        if e["rot_deg"] > WARN_DEG or e["trans_mm"] > WARN_MM:
            out.append(f"{what}: check the result before use")
    return out
