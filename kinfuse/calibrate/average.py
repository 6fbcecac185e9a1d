"""`--method skeleton-average`: the paper's calibration from joint orientations, done properly.

Every joint confident in both sensors at one instant gives a rotation dst <- src from its two
reported orientations, R_j = R_dst,j R_src,j'. These are averaged by rotation averaging (the
chordal L2 mean, Hartley et al. 2013, via scipy's Rotation.mean), robustly: per-joint rotations
more than OUTLIER_DEG from a robust centre are rejected first. Real k4abt orientations scatter
12 deg (median) about the truth and 11.5% are over 30 deg off (mirrored joint frames of a body
seen from behind), so a plain mean is pulled by the mirrored ones.

The translation is then solved for the averaged rotation from the joint positions: the mean of
p_dst - R p_src over the confident joints (left/right swaps repaired first). The paper's own
translation, the mean of each joint's p_dst - R_j p_src, multiplies every joint's orientation
error by its lever arm (metres from the sensor): on real recordings it gave 355 mm rms and was
329 mm off on held-out sets, against 34 mm for `skeleton`.
"""

from __future__ import annotations

import numpy as np

from kinfuse.calibrate.estimate import PairEstimate
from kinfuse.calibrate.fit import centre_joints, fit_rigid, residuals_mm, resolve_flips
from kinfuse.errors import CalibrationError, CalibrationInputError
from kinfuse.geometry import make_transform, quat_to_matrix
from kinfuse.skeleton import Confidence, JointSet

OUTLIER_DEG = 30.0  # a per-joint rotation this far from the robust centre is mirrored or wrong
MIN_KEPT_FRACTION = 0.5  # fewer inside: the orientations do not agree on one rotation
MIN_SAMPLES = 30
TRIM_FACTOR = 2.5  # translation: joints beyond this many median residuals are left out


def _robust_centre(Rj: np.ndarray, joint: np.ndarray):
    """A rotation near the bulk of `Rj` (K, 3, 3) despite a minority of mirrored ones: the
    medoid of the per-joint-type chordal means (each joint type's mean is pulled only by its own
    outliers; the medoid of those ignores the joint types that are off)."""
    from scipy.spatial.transform import Rotation

    means = [Rotation.from_matrix(Rj[joint == j]).mean() for j in np.unique(joint)]
    if len(means) == 1:
        return means[0]
    M = Rotation.concatenate(means)
    d = np.array([(M * m.inv()).magnitude().sum() for m in means])
    return means[int(np.argmin(d))]


def average_rotation(Rj: np.ndarray, joint: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, kept mask): the chordal L2 mean of the per-joint rotations within OUTLIER_DEG of a
    robust centre, re-centred until the kept set is stable."""
    from scipy.spatial.transform import Rotation

    rots = Rotation.from_matrix(Rj)
    centre = _robust_centre(Rj, joint)
    keep = np.ones(len(Rj), bool)
    for _ in range(5):
        new = (rots * centre.inv()).magnitude() <= np.radians(OUTLIER_DEG)
        if not new.any():
            return centre.as_matrix(), new
        centre = rots[new].mean()
        if np.array_equal(new, keep):
            break
        keep = new
    return centre.as_matrix(), keep


def estimate_skeleton_average(corr, joint_set: JointSet, min_conf: int = Confidence.MEDIUM,
                              ) -> PairEstimate:
    """See the module docstring. Raises CalibrationError when the orientations do not agree on
    one rotation (most per-joint rotations are outliers)."""
    pair = f"sensors {corr.src} and {corr.dst}"
    both = (corr.src_conf >= min_conf) & (corr.dst_conf >= min_conf)
    if both.sum() < MIN_SAMPLES:
        raise CalibrationInputError(f"{pair}: fewer than {MIN_SAMPLES} joints seen at MEDIUM "
                                    "confidence or better by both")
    # left/right swaps first (from the centre joints' positions, which a swap leaves in place):
    # a swapped frame pairs a left joint's orientation with the right one's
    centre = centre_joints(joint_set)
    w = both.astype(float)
    T0, _ = fit_rigid(corr.src_mm[:, centre], corr.dst_mm[:, centre], w[:, centre], iterations=4)
    src, w2, flipped = resolve_flips(T0, corr.src_mm, corr.dst_mm, w, joint_set.mirror)
    use = w2 > 0
    # frames seen mirrored by one sensor (relative to the other) turn every joint frame by
    # ~180 deg (measured: 175 deg median), relabelled or not: their orientations are left out
    rot_use = use & ~flipped[:, None]
    if rot_use.sum() < MIN_SAMPLES:
        raise CalibrationError(f"{pair}: skeleton-average: almost every frame is seen mirrored "
                               "by one of the sensors; use --method skeleton")
    _f, j_idx = np.nonzero(rot_use)
    Rj = quat_to_matrix(corr.dst_quat[rot_use]) @ np.swapaxes(
        quat_to_matrix(corr.src_quat[rot_use]), -1, -2)
    R, keep = average_rotation(Rj, j_idx)
    kept = float(keep.mean())
    if kept < MIN_KEPT_FRACTION:
        raise CalibrationError(
            f"{pair}: skeleton-average: only {kept:.0%} of the per-joint rotations lie within "
            f"{OUTLIER_DEG:.0f} deg of their robust mean: the joint orientations do not agree on "
            "one rotation; use --method skeleton")
    # translation for the averaged rotation, from the positions (see the module docstring)
    d = corr.dst_mm - src @ R.T  # (F, J, 3): p_dst - R p_src
    t = np.median(d[use], axis=0)
    inl = use.copy()
    for _ in range(3):
        r = np.linalg.norm(d - t, axis=-1)
        inl = use & (r <= max(TRIM_FACTOR * np.median(r[use]), 10.0))
        t = d[inl].mean(axis=0)
    T = make_transform(R, t)
    res = residuals_mm(T, src, corr.dst_mm)
    rms = float(np.sqrt(np.mean(res[inl] ** 2)))
    frames = int(inl.any(axis=1).sum())
    n_eff = max(frames / 10.0, 1.0)  # frames are not independent (slow per-body bias)
    ang = np.degrees(np.array([np.arccos(np.clip((np.trace(R.T @ M) - 1) / 2, -1, 1))
                               for M in Rj[keep][:: max(1, keep.sum() // 2000)]]))
    rot_sigma = float(np.sqrt(np.mean(ang**2)) / np.sqrt(n_eff))
    per_frame = np.array([d[f][inl[f]].mean(axis=0) for f in np.nonzero(inl.any(axis=1))[0]])
    trans_sigma = float(np.linalg.norm(per_frame.std(axis=0)) / np.sqrt(n_eff))
    information, pivot = _information(corr, R, Rj[keep], np.nonzero(rot_use)[0][keep], d, t,
                                      inl, src @ R.T + t)
    return PairEstimate(
        corr.src, corr.dst, T, "skeleton-average", frames_used=frames,
        points_used=int(inl.sum()), residual_rms_mm=rms, rot_sigma_deg=rot_sigma,
        trans_sigma_mm=trans_sigma,
        info={"frames_paired": corr.n_frames, "body_pairs": [list(p) for p in corr.track_pairs],
              "flipped_frames": int(flipped.sum()),
              "rotations_kept": round(kept, 4), "rotations_used": int(len(Rj)),
              "median_residual_mm": float(np.median(res[use])),
              "pivot_mm": [float(v) for v in pivot]},
        information=information,
    )


def _information(corr, R, Rj, frame_of, d, t, inl, moved) -> tuple[np.ndarray, np.ndarray]:
    """6x6 information (graph.INFORMATION_CONVENTION) of the averaged rotation and the
    translation solved for it, and its pivot (the mean joint position in dst).

    Rotation: the kept per-joint rotations' residuals summed per frame, with the long-run
    covariance over frames that skeleton.py uses (a joint's orientation error drifts over a
    second or so); translation: the per-frame mean offsets, as the skeleton fit's (the
    tracker's per-body offset, skeleton._bias_mean_cov). Uncorrelated about the pivot."""
    from scipy.spatial.transform import Rotation

    from kinfuse.calibrate.skeleton import _bias_mean_cov, _long_run_cov, _track_segments
    from kinfuse.geometry import move_information

    rv = Rotation.from_matrix(Rj @ R.T).as_rotvec()
    g = np.zeros((corr.n_frames, 3))
    np.add.at(g, frame_of, rv)
    segments = _track_segments(corr, corr.n_frames)
    frames = np.unique(frame_of)
    cov_rot = _long_run_cov(corr.t_usec[frames], g[frames],
                            segments[frames] if segments is not None else None) / len(rv) ** 2
    has = inl.any(axis=1)
    cnt = inl.sum(axis=1)[has].astype(float)
    off = np.where(inl[..., None], d - t, 0.0).sum(axis=1)[has] / cnt[:, None]
    cov_t = _bias_mean_cov(corr.t_usec[has], off, cnt,
                           segments[has] if segments is not None else None)
    pivot = moved[inl].mean(axis=0)
    info_c = np.zeros((6, 6))
    info_c[:3, :3] = np.linalg.inv(cov_rot + np.eye(3) * 1e-14)
    info_c[3:, 3:] = np.linalg.inv(cov_t + np.eye(3) * 1e-6)
    return move_information(info_c, pivot), pivot
