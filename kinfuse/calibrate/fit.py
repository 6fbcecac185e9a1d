"""Robust rigid fits of one person's joints seen by two sensors, and left/right flip repair.

Left/right swaps (a body seen from behind reported as facing the sensor, DESIGN.md) do not move
the joints on the body's centre line, so a first fit uses only those; each frame is then
relabelled where the mirrored labelling fits better. fit_rigid trims outlier joints and frames.
"""

from __future__ import annotations

import warnings

import numpy as np

from kinfuse.errors import CalibrationError
from kinfuse.geometry import apply_transform, kabsch
from kinfuse.skeleton import JointSet

TRIM_FACTOR = 2.5  # x median residual norm: ~3.8 sigma for isotropic 3-D noise
MIN_TRIM_MM = 10.0
FLIP_MARGIN = 0.8  # mirrored labelling must cut the frame's residual by 20% to be taken


def centre_joints(js: JointSet) -> np.ndarray:
    """Joints that a left/right swap leaves in place (spine, neck, head, nose)."""
    return np.nonzero(js.mirror == np.arange(js.n_joints))[0]


def residuals_mm(T: np.ndarray, src_mm: np.ndarray, dst_mm: np.ndarray) -> np.ndarray:
    return np.linalg.norm(apply_transform(T, src_mm) - dst_mm, axis=-1)


def _centred_kabsch(src, dst, w):
    """Kabsch on per-frame centred joints: rotation from body shape only, translation from the
    weighted mean of per-frame centroid offsets. A per-frame offset common to all joints (the
    tracker's slowly drifting body bias) then cannot tilt the rotation."""
    W = w.sum(axis=1)
    ok = W > 0
    cs = np.where(ok[:, None], (w[..., None] * src).sum(1) / np.where(ok, W, 1)[:, None], 0)
    cd = np.where(ok[:, None], (w[..., None] * dst).sum(1) / np.where(ok, W, 1)[:, None], 0)
    H = np.einsum("fj,fja,fjb->ab", w, src - cs[:, None], dst - cd[:, None])
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    t = (W[ok, None] * (cd[ok] - cs[ok] @ R.T)).sum(0) / W[ok].sum()
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T, cs, cd


def _frame_median(r: np.ndarray) -> np.ndarray:
    """Per-frame median of the usable joints' residuals (NaN where none is usable)."""
    with warnings.catch_warnings():  # frames without a usable joint: NaN, said once below
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmedian(r, axis=1)


def fit_rigid(src_mm: np.ndarray, dst_mm: np.ndarray, weights: np.ndarray, iterations: int = 8,
              joint_weights: bool = False, centre_frames: bool = False,
              ) -> tuple[np.ndarray, np.ndarray]:
    """Weighted Kabsch with iterative trimming of outlier joints and frames.

    src_mm, dst_mm: (F, J, 3); weights: (F, J), 0 for unusable joints. With `joint_weights`,
    each joint column is weighted by the inverse of its residual variance. With
    `centre_frames`, the rotation comes from per-frame centred joints (see _centred_kabsch) and
    joints are trimmed on their shape residual, frames on their centroid offset. Returns
    (T dst <- src, inlier mask (F, J)).
    """
    usable = weights > 0
    if usable.sum() < 3:
        raise CalibrationError("fewer than 3 usable joints to fit a transform")
    inl = usable.copy()
    w = weights.astype(float)
    T = np.eye(4)
    for _ in range(iterations):
        if inl.sum() < 3:
            break
        if centre_frames:
            T, cs, cd = _centred_kabsch(src_mm, dst_mm, np.where(inl, w, 0.0))
            R = T[:3, :3]
            shape = np.linalg.norm((src_mm - cs[:, None]) @ R.T - (dst_mm - cd[:, None]), axis=-1)
            offset = np.linalg.norm(cs @ R.T + T[:3, 3] - cd, axis=-1)
            has = inl.any(axis=1)
            med = np.median(shape[inl])
            thr = max(TRIM_FACTOR * med, MIN_TRIM_MM)
            off_thr = max(TRIM_FACTOR * np.median(offset[has]), 3 * MIN_TRIM_MM) if has.any() \
                else np.inf
            rf = np.where(usable, shape, np.nan)
            frame_med = _frame_median(rf)
            frame_ok = (np.nan_to_num(frame_med, nan=np.inf) <= thr) & (offset <= off_thr)
            r = shape
        else:
            T = kabsch(src_mm[inl], dst_mm[inl], w[inl])
            r = residuals_mm(T, src_mm, dst_mm)
            med = np.median(r[inl])
            thr = max(TRIM_FACTOR * med, MIN_TRIM_MM)
            # A frame whose typical joint is off (flip, wrong person, time glitch) goes whole.
            rf = np.where(usable, r, np.nan)
            frame_med = _frame_median(rf)
            frame_ok = np.nan_to_num(frame_med, nan=np.inf) <= thr
        new = usable & (r <= thr) & frame_ok[:, None]
        if joint_weights:
            ss = np.where(new, r * r, 0.0).sum(axis=0)
            cnt = new.sum(axis=0)
            var = np.where(cnt > 0, ss / np.maximum(cnt, 1), np.inf)
            floor = np.nanmedian(var[np.isfinite(var)]) * 0.05 if np.isfinite(var).any() else 1
            w = weights / np.maximum(var, floor)[None, :]
        if np.array_equal(new, inl) and not joint_weights:
            break
        inl = new
    return T, inl


def resolve_flips(T: np.ndarray, src_mm: np.ndarray, dst_mm: np.ndarray, weights: np.ndarray,
                  mirror: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Relabel src frames left/right where that fits `T` better. Returns (src, weights, flipped)."""
    r0 = residuals_mm(T, src_mm, dst_mm)
    r1 = residuals_mm(T, src_mm[:, mirror], dst_mm)
    w1 = weights[:, mirror] * (weights > 0)
    w0 = weights * (weights[:, mirror] > 0)  # compare both labellings on the same joints
    with np.errstate(invalid="ignore"):
        e0 = (w0 * r0 * r0).sum(1) / w0.sum(1)
        e1 = (w1 * r1 * r1).sum(1) / w1.sum(1)
    flipped = np.nan_to_num(e1, nan=np.inf) < FLIP_MARGIN**2 * np.nan_to_num(e0, nan=np.inf)
    src = np.where(flipped[:, None, None], src_mm[:, mirror], src_mm)
    w = np.where(flipped[:, None], weights[:, mirror], weights)
    return src, w, flipped
