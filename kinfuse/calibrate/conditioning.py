"""Whether a pose set constrains all six degrees of freedom, from the fit itself.

A rigid fit of joints is degenerate only when the joints both sensors saw confidently lie along
a line (rotation about it is then free) or so few frames are left that a direction is as good as
free; how far the person walked does not enter. Real recordings showed why: sets of one person
exercising in place (pelvis path spread 110 mm) calibrated to 0.61 deg / 22.7 mm agreement
between sets, and 2 s of standing gave full accuracy, because 32 joints of a standing body span
a volume (about 1.6 m x 0.5 m x 0.2 m).

Two measures: the principal rms extents of the per-frame centred joints (the rotation's lever
arms, geometric, no noise model needed) and the per-axis 1-sigma of the fit's covariance
(rotation deg, position of the source sensor mm, per axis of the destination's frame).
"""

from __future__ import annotations

import numpy as np

from kinfuse.errors import CalibrationInputError
from kinfuse.geometry import skew

# Rotation about an axis needs joints off it: the lever is the rms distance of the joints from
# the axis. A body's limbs give ~250 mm about its long axis; below this they are on one line
# (only the spine confident, or a tracker that reports every joint at one point).
MIN_LEVER_MM = 30.0
# 1-sigma beyond which a direction counts as unconstrained (a real fit is at ~0.1-0.5 deg)
MAX_ROT_SIGMA_DEG = 5.0
MAX_POS_SIGMA_MM = 500.0
WARN_ROT_SIGMA_DEG = 1.0
WARN_POS_SIGMA_MM = 50.0
AXES = "xyz"


def joint_spread_mm(src_mm: np.ndarray, used: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Principal rms extents (3,) of the used joints about each frame's centroid (largest
    first) and their axes (3, 3) as rows, in the frame of `src_mm`."""
    w = used.astype(float)
    W = w.sum(axis=1)
    ok = W > 0
    if not ok.any():
        return np.zeros(3), np.eye(3)
    c = (w[ok, :, None] * src_mm[ok]).sum(1) / W[ok, None]
    a = src_mm[ok] - c[:, None]
    a = np.where(used[ok][..., None], a, 0.0)
    S = np.einsum("fj,fja,fjb->ab", w[ok], a, a) / w[ok].sum()
    ev, V = np.linalg.eigh(S)
    order = np.argsort(ev)[::-1]
    return np.sqrt(np.clip(ev[order], 0, None)), V[:, order].T


def levers_mm(spread: np.ndarray) -> np.ndarray:
    """Lever arm (rms distance from the axis) for rotation about each principal axis."""
    e2 = spread**2
    return np.sqrt(np.array([e2[1] + e2[2], e2[0] + e2[2], e2[0] + e2[1]]))


def check_spread(spread: np.ndarray, axes: np.ndarray, pair: str, frame: str) -> None:
    """Refuse joints on a line: rotation about the line is free."""
    lever = levers_mm(spread)
    if lever.min() >= MIN_LEVER_MM:
        return
    k = int(np.argmin(lever))
    axis = ", ".join(f"{v:+.2f}" for v in axes[k])
    raise CalibrationInputError(
        f"{pair}: rotation about one axis is unconstrained: the joints both sensors saw "
        f"confidently span {spread[0]:.0f} x {spread[1]:.0f} x {spread[2]:.0f} mm (rms), a line "
        f"along ({axis}) in {frame}'s frame (a body spans ~150 mm about any axis): the tracker "
        "reports one line of joints (only the spine confident, or every joint at one point); "
        "record the person's whole body in view of both sensors")


def axis_sigmas(info_pivot: np.ndarray, pivot: np.ndarray, t_mm: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis 1-sigma (rotation deg (3,), source position mm (3,)) from the 6x6 information
    of a fit about `pivot` (left perturbation in the destination frame)."""
    cov = np.linalg.pinv(info_pivot)
    # about the pivot, the source origin t moves by omega x (t - pivot) + v
    J = np.hstack([-skew(np.asarray(t_mm, float) - pivot), np.eye(3)])
    rot = np.degrees(np.sqrt(np.clip(np.diag(cov[:3, :3]), 0, None)))
    pos = np.sqrt(np.clip(np.diag(J @ cov @ J.T), 0, None))
    return rot, pos


def check_sigmas(rot_deg: np.ndarray, pos_mm: np.ndarray, pair: str, frame: str,
                 frames: int) -> list[str]:
    """Refuse a direction whose 1-sigma says it is as good as free; warnings for weak ones."""
    if rot_deg.max() > MAX_ROT_SIGMA_DEG or pos_mm.max() > MAX_POS_SIGMA_MM:
        k = int(np.argmax(rot_deg / MAX_ROT_SIGMA_DEG))
        kp = int(np.argmax(pos_mm / MAX_POS_SIGMA_MM))
        what = (f"rotation about {frame}'s {AXES[k]} axis to {rot_deg[k]:.1f} deg"
                if rot_deg[k] / MAX_ROT_SIGMA_DEG >= pos_mm[kp] / MAX_POS_SIGMA_MM
                else f"position along {frame}'s {AXES[kp]} axis to {pos_mm[kp]:.0f} mm")
        raise CalibrationInputError(
            f"{pair}: the {frames} frames used fix {what} (1 sigma) only: that direction is "
            "unconstrained; record longer (2 s or more) with the person's whole body seen by "
            "both sensors")
    out = []
    if rot_deg.max() > WARN_ROT_SIGMA_DEG or pos_mm.max() > WARN_POS_SIGMA_MM:
        out.append(f"{pair}: weakly constrained: 1 sigma rotation "
                   f"{'/'.join(f'{v:.2f}' for v in rot_deg)} deg, position "
                   f"{'/'.join(f'{v:.0f}' for v in pos_mm)} mm (x/y/z of {frame}); record longer")
    return out
