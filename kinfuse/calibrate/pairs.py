"""Step 1 of body calibration: one skeleton estimate per sensor pair, each checked before use.

Checks, in order, each with its own message (a pair that fails is left out of the pose graph
with its reason; with two sensors the reason is the error):
- association (associate.py): a person co-visible, rigidly consistent, no time offset;
- conditioning (conditioning.py): every direction constrained;
- the residual of every confident joint after the fit: a median above PLAUSIBLE_MM is not a
  calibration, and diagnose.py says what it looks like (time offset, mirrored, two people);
- held-out agreement (selfcheck.py): the fits on the first and the second half of the time;
  where they disagree more than the fit's own uncertainty says, that uncertainty is scaled up
  to match (uncertainty.py).
"""

from __future__ import annotations

import itertools
import logging

from kinfuse.calibrate.associate import associate
from kinfuse.calibrate.average import estimate_skeleton_average
from kinfuse.calibrate.diagnose import PLAUSIBLE_MM, diagnose, explain
from kinfuse.calibrate.estimate import PairEstimate
from kinfuse.calibrate.selfcheck import check_halves
from kinfuse.calibrate.skeleton import estimate_skeleton
from kinfuse.calibrate.uncertainty import held_out_inflation
from kinfuse.errors import CalibrationError, CalibrationInputError

_log = logging.getLogger(__name__)


def estimate_pair(src, dst, method: str, wanted: dict[str, int]):
    """(PairEstimate, Correspondence) of one pair of SensorBodies, checked; raises
    CalibrationError (or its bad-input subclass) naming what is wrong."""
    if method == "skeleton-average" and not (src.has_orientations and dst.has_orientations):
        raise CalibrationInputError(
            f"sensors {src.sensor} and {dst.sensor}: skeleton-average needs joint orientations, "
            "which the body streams do not carry; use --method skeleton")
    estimator = estimate_skeleton_average if method == "skeleton-average" else estimate_skeleton
    corr = associate(src, dst, wanted.get(src.sensor), wanted.get(dst.sensor))
    est = estimator(corr, dst.joint_set)
    med = est.info.get("median_residual_mm", 0.0)
    if med > PLAUSIBLE_MM:
        a, b, _n = corr.track_pairs[0]  # the seed: the reference person
        m = diagnose(src, src.track(a), dst, dst.track(b), med)
        raise CalibrationInputError(explain(m, f"sensors {src.sensor} and {dst.sensor}", src))
    est.warnings += check_halves(corr, est, estimator, dst.joint_set)
    info = est.info
    _log.info("%s->%s: %s fit on %d frames, %d flipped, %s joints trimmed", src.sensor,
              dst.sensor, est.method, est.frames_used, info.get("flipped_frames", 0),
              info.get("joints_trimmed", "-"))
    if info.get("orientations_used") is False:  # a fallback worth knowing
        _log.info("%s->%s: joint orientations not used (%s): the rotation rests on the body "
                  "shapes alone", src.sensor, dst.sensor,
                  "too few confident or too scattered" if info.get("orientations_in_streams")
                  else "the streams carry none")
    f_rot, f_trans = held_out_inflation(est)
    if max(f_rot, f_trans) > 1.0:
        est.info["held_out_inflation"] = [round(f_rot, 2), round(f_trans, 2)]
        _log.info("%s->%s: the halves of the time disagree more than the fit says: its "
                 "uncertainty scaled up (variance x%.1f rotation, x%.1f translation)",
                 src.sensor, dst.sensor, f_rot, f_trans)
    return est, corr


def skeleton_pairs(bodies: dict, order: list[str], method: str, wanted: dict[str, int],
                   progress) -> tuple[list[PairEstimate], dict, dict[str, list[str]], list[str]]:
    """Every pair of `order` (the later sensor of each pair is the source). Returns (edges,
    correspondences by (src, dst), failure reasons per sensor, failure messages)."""
    pairs = list(itertools.combinations(order, 2))
    edges: list[PairEstimate] = []
    corrs = {}
    reasons: dict[str, list[str]] = {n: [] for n in order}
    errors: list[CalibrationError] = []
    for k, (dst, src) in enumerate(pairs):
        progress(k, len(pairs), f"skeletons {src}->{dst}")
        try:
            est, corr = estimate_pair(bodies[src], bodies[dst], method, wanted)
        except CalibrationError as e:
            errors.append(e)
            reasons[src].append(str(e))
            reasons[dst].append(str(e))
            continue
        corrs[(src, dst)] = corr
        edges.append(est)
    return edges, corrs, reasons, errors
