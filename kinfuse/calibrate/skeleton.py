"""Skeleton-based pair calibration (`--method skeleton`): robust weighted Kabsch over co-visible
joints, with an honest 6x6 information for the pose graph. The paper's per-joint averaging is
average.py.

Left/right swaps (a body seen from behind reported as facing the sensor) do not move the joints
on the body's centre line, so the first fit uses only those; each frame is then relabelled where
the mirrored labelling fits better, and the final fit uses every confident joint with per-joint
weights from their residual spread (hands and feet are noisier than the spine), trimming outlier
joints and frames.
"""

from __future__ import annotations

import numpy as np

from kinfuse.calibrate.conditioning import axis_sigmas, check_sigmas, check_spread, joint_spread_mm
from kinfuse.calibrate.estimate import PairEstimate
from kinfuse.calibrate.fit import centre_joints, fit_rigid, residuals_mm, resolve_flips
from kinfuse.geometry import make_transform, move_information, quat_to_matrix
from kinfuse.skeleton import Confidence, JointSet

HAC_BIN_USEC = 200_000  # frames are summed in bins this long for the long-run covariances

def _sigmas(src_mm: np.ndarray, inl: np.ndarray, rms: float) -> tuple[float, float]:
    """Rough 1-sigma rotation (deg) and translation (mm) of a Kabsch fit on the inliers.

    Frames are not independent (slow per-track bias), so count frames at most once per 10.
    """
    pts = src_mm[inl]
    n_eff = max(1.0, inl.sum() / 10.0)
    lever = np.sqrt(np.mean(np.sum((pts - pts.mean(0)) ** 2, axis=1))) if len(pts) else 1.0
    rot = np.degrees(rms / (max(lever, 1.0) * np.sqrt(n_eff)))
    return float(rot), float(rms / np.sqrt(n_eff))


def _long_run_cov(t_usec: np.ndarray, g: np.ndarray, segments: np.ndarray | None,
                  max_lag_usec: int = 10_000_000) -> np.ndarray:
    """Covariance of sum_f g_f (F, k) for serially correlated terms: the per-bin covariance
    times the integrated autocorrelation, summed over lags (within a segment) until the
    autocorrelation of consecutive lag pairs turns negative (Geyer's initial positive sequence;
    stable on a short record where a long-bandwidth kernel estimate is not)."""
    seg = np.zeros(len(t_usec), np.int64) if segments is None else segments
    b = (t_usec - t_usec.min()) // HAC_BIN_USEC
    n_bins = int(b.max()) + 1
    keys = seg * n_bins + b
    uk, inv = np.unique(keys, return_inverse=True)
    G = np.zeros((len(uk), g.shape[1]))
    np.add.at(G, inv.ravel(), g)
    sb, bb = uk // n_bins, uk % n_bins
    full = np.zeros((int(sb.max()) + 1, n_bins, g.shape[1]))  # segment x time bin, 0 if empty
    full[sb, bb] = G
    c0 = float(np.einsum("sbk,sbk->", full, full))
    if c0 <= 0:
        return G.T @ G
    rho = [float(np.einsum("sbk,sbk->", full[:, k:], full[:, :-k])) / c0
           for k in range(1, min(n_bins, max_lag_usec // HAC_BIN_USEC + 1))]
    factor = 1.0
    for k in range(0, len(rho) - 1, 2):
        pair = rho[k] + rho[k + 1]
        if pair <= 0:
            break
        factor += 2 * pair
    return G.T @ G * factor


def _ou_mean_factor(duration_s: np.ndarray, tau_s: float) -> np.ndarray:
    """Var(mean of an Ornstein-Uhlenbeck record of this duration) / its stationary variance."""
    x = np.maximum(duration_s, 1e-3) / tau_s
    return np.minimum(2.0 / x * (1.0 - (1.0 - np.exp(-x)) / x), 1.0)


def _bias_mean_cov(t_usec: np.ndarray, off: np.ndarray, w: np.ndarray,
                   segments: np.ndarray | None) -> np.ndarray:
    """Covariance of the weighted mean of per-frame centroid offsets (F, 3) whose error is the
    body tracker's per-body offset, credited no averaging over time or over body tracks.

    Why none: the offset is where the tracker puts the skeleton inside a body it sees from one
    side (its depth behind the surface, its lean), so it persists while the person faces the
    sensors the way they do, and a person lost and found again under a new id is seen from the
    same side; one recording cannot say how long it lasts (a long-run variance from 20-40 s of
    one track is too optimistic, and different sets of one real rig disagreed by 0.61 deg /
    22.7 mm rms, selfcheck.py). Its size is the offsets' weighted spread about each segment's
    (group of linked body tracks') mean: a lower bound of the offset's own spread.
    """
    seg = np.zeros(len(t_usec), np.int64) if segments is None else segments
    spread = np.zeros((3, 3))
    for g in np.unique(seg):
        m = seg == g
        wg, og = w[m], off[m]
        d = og - (wg[:, None] * og).sum(0) / wg.sum()
        spread += (wg[:, None] * d).T @ d
    return spread / max(w.sum(), 1e-12)


def _track_segments(corr, n_frames: int) -> np.ndarray | None:
    """Per frame of a Correspondence: which group of body tracks it comes from (track pairs
    linked by a shared track in either sensor share their bias)."""
    pairs = getattr(corr, "track_pairs", None)
    if not pairs or sum(p[2] for p in pairs) != n_frames:
        return None
    parent = list(range(len(pairs)))

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i, a in enumerate(pairs):
        for j in range(i):
            if a[0] == pairs[j][0] or a[1] == pairs[j][1]:
                parent[find(i)] = find(j)
    group = np.array([find(i) for i in range(len(pairs))])
    return np.repeat(group, [p[2] for p in pairs])


def skeleton_information(T: np.ndarray, src_mm: np.ndarray, dst_mm: np.ndarray,
                         inl: np.ndarray, t_usec: np.ndarray,
                         segments: np.ndarray | None = None, at_pivot: bool = False
                         ) -> tuple[np.ndarray, np.ndarray]:
    """6x6 information (graph.INFORMATION_CONVENTION) of a centred-Kabsch fit, from its residuals.

    Rotation from the body shapes (per-frame centred joints, each joint weighted by its residual
    variance) with an autocorrelation-consistent sandwich covariance (per-joint errors drift
    over a second or so); translation from the per-frame centroid offsets, whose error is the
    tracker's per-body bias (see _bias_mean_cov: a nonparametric long-run variance from 30 s is
    far too optimistic). Rotation and the translation of the pivot (the mean body position in
    dst) are uncorrelated to first order. `segments`: per frame, its group of body tracks.
    Returns (information about the dst origin, or about the pivot with `at_pivot`; the pivot).
    """
    R, t = T[:3, :3], T[:3, 3]
    w = inl.astype(float)
    a = src_mm @ R.T  # src joints rotated into dst orientation
    W = w.sum(axis=1)
    ok = W > 0
    a, b, w, W, tf = a[ok], dst_mm[ok], w[ok], W[ok], t_usec[ok]
    ca = (w[..., None] * a).sum(1) / W[:, None]
    cb = (w[..., None] * b).sum(1) / W[:, None]
    ac, e = a - ca[:, None], (a - ca[:, None]) - (b - cb[:, None])
    var = (w[..., None] * e * e).sum((0, 2)) / np.maximum(3 * w.sum(0), 1)  # per joint, per axis
    wj = w / np.maximum(var, np.median(var[var > 0]) * 0.05 if (var > 0).any() else 1.0)[None]
    # rotation: H = sum w (|a|^2 I - a a'), per-frame gradients sum w (a x e)
    sq = (ac * ac).sum(-1)
    H = (np.einsum("fj,fj->", wj, sq) * np.eye(3) - np.einsum("fj,fja,fjb->ab", wj, ac, ac))
    g = np.einsum("fj,fja->fa", wj, np.cross(ac, e))
    Hi = np.linalg.inv(H)
    seg = segments[ok] if segments is not None else None
    cov_rot = Hi @ _long_run_cov(tf, g, seg) @ Hi
    # translation of the pivot: the weighted mean of the per-frame centroid offsets
    Wf = wj.sum(axis=1)
    off = ca + t - cb
    cov_t = _bias_mean_cov(tf, off, Wf, seg)
    pivot = (Wf[:, None] * cb).sum(0) / Wf.sum()
    info_c = np.zeros((6, 6))
    info_c[:3, :3] = np.linalg.inv(cov_rot + np.eye(3) * 1e-14)
    info_c[3:, 3:] = np.linalg.inv(cov_t + np.eye(3) * 1e-6)
    return info_c if at_pivot else move_information(info_c, pivot), pivot


MIN_ORIENTATION_SAMPLES = 100
ORIENTATION_TRIM = 3.0  # x a joint's median angle: mirrored frames and outliers go


def orientation_rotation(corr, use: np.ndarray, R_ref: np.ndarray,
                         segments: np.ndarray | None = None):
    """Rotation dst <- src from the joints' reported orientations (R_dst R_src' per joint, as in
    the paper's variant), weighted per joint by its scatter, with its 3x3 information (left
    perturbation in dst) from a long-run covariance over frames; None without orientations.

    use: (F, J) joints to use (confident in both, frames not mirrored between the sensors).
    """
    from scipy.spatial.transform import Rotation

    q = corr.src_quat
    if np.allclose(q[..., 0], 1.0) or use.sum() < MIN_ORIENTATION_SAMPLES:
        return None
    f_idx, j_idx = np.nonzero(use)
    Rj = quat_to_matrix(corr.dst_quat[use]) @ np.swapaxes(quat_to_matrix(q[use]), -1, -2)
    R = np.asarray(R_ref, float)
    keep = np.ones(len(Rj), bool)
    for _ in range(3):  # re-centre the tangent space; trim per joint
        rv = Rotation.from_matrix(Rj @ R.T).as_rotvec()
        ang = np.linalg.norm(rv, axis=1)
        order = np.lexsort((ang, j_idx))  # by joint, then angle: each joint's median by index
        counts = np.bincount(j_idx, minlength=use.shape[1])
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        med = np.where(counts > 0, ang[order][np.minimum(starts + counts // 2, len(ang) - 1)], 0)
        keep = ang <= ORIENTATION_TRIM * np.maximum(med[j_idx], 1e-6)
        if keep.sum() < MIN_ORIENTATION_SAMPLES:
            return None
        var = np.bincount(j_idx[keep], (ang[keep] ** 2), use.shape[1]) / np.maximum(
            3 * np.bincount(j_idx[keep], minlength=use.shape[1]), 1)
        w = np.where(keep, 1.0 / np.maximum(var[j_idx], 1e-12), 0.0)
        step = (w[:, None] * rv).sum(0) / w.sum()
        R = Rotation.from_rotvec(step).as_matrix() @ R
    rv = Rotation.from_matrix(Rj @ R.T).as_rotvec()
    g = np.zeros((use.shape[0], 3))
    np.add.at(g, f_idx, w[:, None] * rv)
    frames = np.unique(f_idx)
    seg = segments[frames] if segments is not None else None
    cov = _long_run_cov(corr.t_usec[frames], g[frames], seg) / w.sum() ** 2
    return R, np.linalg.inv(cov + np.eye(3) * 1e-14)


def estimate_skeleton(corr, joint_set: JointSet, min_conf: int = Confidence.MEDIUM,
                      ) -> PairEstimate:
    """Robust weighted Kabsch on a Correspondence (see the module docstring)."""
    from kinfuse.skeleton import DEFAULT_WEIGHTS

    both = (corr.src_conf >= min_conf) & (corr.dst_conf >= min_conf)
    conf_w = np.minimum(DEFAULT_WEIGHTS[corr.src_conf], DEFAULT_WEIGHTS[corr.dst_conf]) * both
    pair = f"sensors {corr.src} and {corr.dst}"
    spread, axes = joint_spread_mm(corr.src_mm, both)
    check_spread(spread, axes, pair, corr.src)
    centre = centre_joints(joint_set)
    T0, _ = fit_rigid(corr.src_mm[:, centre], corr.dst_mm[:, centre], conf_w[:, centre])
    src, w, flipped = resolve_flips(T0, corr.src_mm, corr.dst_mm, conf_w, joint_set.mirror)
    T, inl = fit_rigid(src, corr.dst_mm, w, iterations=10, joint_weights=True,
                       centre_frames=True)
    segments = _track_segments(corr, corr.n_frames)
    info_c, pivot = skeleton_information(T, src, corr.dst_mm, inl, corr.t_usec, segments,
                                         at_pivot=True)
    # the body shapes hold rotation only over ~0.5 m; the joints' orientations, where the
    # streams carry them, add an independent measure of it (frames mirrored between the two
    # sensors left out): combined by information about the pivot, which stays where it was
    oriented = orientation_rotation(corr, (w > 0) & ~flipped[:, None], T[:3, :3], segments)
    if oriented is not None:
        from scipy.spatial.transform import Rotation

        R_o, info_o = oriented
        info_s = info_c[:3, :3]
        w_o = Rotation.from_matrix(R_o @ T[:3, :3].T).as_rotvec()
        dR = Rotation.from_rotvec(np.linalg.solve(info_s + info_o, info_o @ w_o)).as_matrix()
        T = make_transform(dR @ T[:3, :3], pivot - dR @ (pivot - T[:3, 3]))
        # two independent measures of one rotation: if they disagree more than their
        # uncertainties allow, both were too confident (Birge ratio)
        chi2 = float(w_o @ np.linalg.solve(np.linalg.inv(info_s) + np.linalg.inv(info_o), w_o))
        info_c[:3, :3] = (info_s + info_o) / max(1.0, chi2 / 3.0)
    r = residuals_mm(T, src, corr.dst_mm)
    rms = float(np.sqrt(np.mean(r[inl] ** 2)))
    frames = int(inl.any(axis=1).sum())
    rot_s, trans_s = _sigmas(src, inl, rms)
    rot_xyz, pos_xyz = axis_sigmas(info_c, pivot, T[:3, 3])
    notes = check_sigmas(rot_xyz, pos_xyz, pair, corr.dst, frames)
    est = PairEstimate(
        corr.src, corr.dst, T, "skeleton", frames_used=frames, points_used=int(inl.sum()),
        residual_rms_mm=rms, rot_sigma_deg=rot_s, trans_sigma_mm=trans_s,
        info={"flipped_frames": int(flipped.sum()), "frames_paired": corr.n_frames,
              "joints_trimmed": int((w > 0).sum() - inl.sum()),
              "body_pairs": [list(p) for p in corr.track_pairs],
              # every confident joint, trimmed or not: what a misfit shows (diagnose.py)
              "median_residual_mm": float(np.median(r[w > 0])),
              "joint_spread_mm": [round(float(v), 1) for v in spread],
              "sigma_rot_deg_xyz": [round(float(v), 4) for v in rot_xyz],
              "sigma_pos_mm_xyz": [round(float(v), 2) for v in pos_xyz],
              "pivot_mm": [float(v) for v in pivot]},
        information=move_information(info_c, pivot), warnings=notes,
    )
    est.info["orientations_used"] = oriented is not None
    est.info["orientations_in_streams"] = not np.allclose(corr.src_quat[..., 0], 1.0)
    if frames < 0.5 * corr.n_frames:
        est.warnings.append(f"{corr.src}->{corr.dst}: only {frames} of {corr.n_frames} paired "
                            "frames survived trimming")
    return est
