"""ICP refinement of a pair's skeleton transform on depth (the paper's final method).

Measured on the simulated paper set-up (benchmarks/bench_calibrate.py), plain point-to-plane ICP
(Open3D) and GICP (small_gicp) on the cropped clouds both creep away from the true pose, even when
started there: floor points dominate, their PCA normals are tilted by the sensor's oblique depth
noise, and only a few box faces hold yaw and the horizontal position. So the refinement is split
by what constrains what:
1. each sensor's floor plane (RANSAC on its static depth) fixes roll, pitch and height exactly;
2. yaw and the horizontal position are refined by point-to-plane Gauss-Newton on the roughly
   vertical, locally planar surfaces both sensors see (calibration objects, walls, a person
   standing still), with normal-compatibility rejection and Tukey weights.
Clouds are the temporal median of each sensor's depth frames (noise / ~sqrt(N), moving people
vanish), cropped to a radius around the reference person's positions as in the paper (the floor
beneath, the objects they stood beside), plus the reference person themselves from depth frames
both sensors took at the same instant (the same surfaces in both clouds). Directions the shared
faces leave free (all parallel, as with boxes in one line) are held at the skeleton result by a
weak prior and reported. The result is accepted only if it converged with enough
vertical overlap in two directions, stayed plausibly close to the skeleton start and does not
contradict the skeletons; otherwise the floor alignment alone is kept (never worse than the
skeleton), or the skeleton result when there is no floor.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from kinfuse.geometry import invert_transform, make_transform, transform_error

CROP_RADIUS_MM = 2000.0  # around the reference person's pelvis positions
SCALES_MM = ((20.0, 60.0), (15.0, 30.0), (10.0, 20.0))  # (voxel, max correspondence distance)
MIN_FITNESS = 0.05  # share of vertical source points with a correspondence (walls seen by one
# sensor only count against it, so the number of correspondences, MIN_VERTICAL, matters more)
MAX_INLIER_RMSE_MM = 20.0
MAX_MOVE_DEG = 4.0  # farther than this from the skeleton start is implausible
MAX_MOVE_MM = 200.0
CONVERGED_DEG = 0.01  # the last Gauss-Newton step must be smaller than this
CONVERGED_MM = 0.3
MIN_POINTS = 500
MIN_VERTICAL = 200  # vertical correspondences needed to refine yaw and position
MIN_SPREAD = 0.15  # weaker horizontal normal direction / stronger: two directions of faces
PRIOR_YAW_DEG = 0.5  # the skeleton start's typical error: a soft prior that holds directions
PRIOR_MM = 25.0  # the shared faces leave free where the skeletons put them
NORMAL_DEG = 30.0  # correspondences whose normals differ more are different surfaces
VERTICAL_DEG = 50.0  # a face is "vertical" when its normal is this far from up or more
FLOOR_TOLERANCE_DEG = 10.0  # a sensor's floor must be within this of the skeleton's up


@dataclass
class SensorCloud:
    """One sensor's static depth, in its own depth camera frame (mm)."""

    sensor: str
    points: np.ndarray  # (M, 3) float32, cropped around the reference person
    full: np.ndarray  # (K, 3) float32, the whole static scene (for the floor)
    frames: int = 0
    # the reference person (what moved) per depth frame: times (K,) and K point arrays
    person_t_usec: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    person_points: list = field(default_factory=list)

    @property
    def n_points(self) -> int:
        return len(self.points)


@dataclass
class IcpResult:
    T: np.ndarray  # dst <- src, the refined transform (or the start when rejected)
    accepted: bool
    T_icp: np.ndarray | None = None  # what the refinement reached, accepted or not
    fitness: float = 0.0
    inlier_rmse_mm: float = float("nan")
    src_points: int = 0
    dst_points: int = 0
    frames: int = 0
    moved_deg: float = 0.0
    moved_mm: float = 0.0
    floor_aligned: bool = False
    backend: str = "kinfuse"
    reason: str = ""
    spread: float = 0.0  # weaker / stronger horizontal face direction seen by both
    note: str = ""  # accepted, with a caveat
    scales: list = field(default_factory=list)


def static_depth(depths: list, stride: int = 2) -> np.ndarray:
    """Per-pixel temporal median of depth frames (every `stride`-th row and column), keeping
    only pixels valid and within noise of the median in at least half the frames: the static
    scene with the noise reduced and moving people gone. Returns float32 (H', W') mm, 0 invalid."""
    st = np.stack([d[::stride, ::stride] for d in depths]).astype(np.float32)
    st[st == 0] = np.nan
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN pixels
            med = np.nanmedian(st, axis=0)
    z_m = np.nan_to_num(med) / 1000.0
    tol = np.maximum(30.0, 3.0 * (1.5 + 1.5 * z_m * z_m))  # ~3 sigma of Azure Kinect noise
    near = (np.abs(st - med) <= tol).sum(axis=0)
    return np.where(near >= 0.5 * len(depths), np.nan_to_num(med), 0.0).astype(np.float32)


SYNC_TOLERANCE_USEC = 20_000  # depth frames closer than this were taken at the same instant
PERSON_RADIUS_MM = 900.0  # foreground within this of the reference pelvis is that person


def foreground_depth(depth: np.ndarray, static: np.ndarray, stride: int = 2) -> np.ndarray:
    """What stood in front of the static scene in one frame (people), same layout as static."""
    d = depth[::stride, ::stride].astype(np.float32)
    z_m = d / 1000.0
    tol = np.maximum(50.0, 4.0 * (1.5 + 1.5 * z_m * z_m))
    fg = (d > 0) & ((static == 0) | (d < static - tol))
    return np.where(fg, d, 0.0).astype(np.float32)


def synchronised_person(src: SensorCloud, dst: SensorCloud,
                        tolerance_usec: int = SYNC_TOLERANCE_USEC):
    """The person's points from depth frames both sensors took at the same instant, stacked
    (the same physical surfaces in both), or two empty arrays."""
    empty = np.zeros((0, 3))
    if not len(src.person_t_usec) or not len(dst.person_t_usec):
        return empty, empty, 0
    j = np.searchsorted(dst.person_t_usec, src.person_t_usec)
    sp, dp = [], []
    used = set()
    for i, t in enumerate(src.person_t_usec):
        cand = [k for k in (j[i] - 1, j[i]) if 0 <= k < len(dst.person_t_usec)]
        if not cand:
            continue
        k = min(cand, key=lambda k: abs(int(dst.person_t_usec[k]) - int(t)))
        if abs(int(dst.person_t_usec[k]) - int(t)) <= tolerance_usec and k not in used:
            used.add(k)
            sp.append(src.person_points[i])
            dp.append(dst.person_points[k])
    if not sp:
        return empty, empty, 0
    return np.concatenate(sp).astype(float), np.concatenate(dp).astype(float), len(sp)


def crop_frame(points_mm: np.ndarray, centres_mm: np.ndarray,
               radius_mm: float = CROP_RADIUS_MM) -> np.ndarray:
    """Points within `radius_mm` of any of the centres (K, 3) (the reference person's path)."""
    from scipy.spatial import cKDTree

    if len(points_mm) == 0 or len(centres_mm) == 0:
        return points_mm[:0]
    d, _ = cKDTree(np.atleast_2d(centres_mm)).query(points_mm, distance_upper_bound=radius_mm)
    return points_mm[np.isfinite(d)]


# --- backends kept for comparison (benchmarks): whole 6-DOF registration by a library ---------


def _open3d_cloud(points: np.ndarray, voxel: float):
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pc = pc.voxel_down_sample(voxel)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * voxel, max_nn=30))
    return pc


def _register_open3d(src_pts, dst_pts, T, scales, iterations=30):
    import open3d as o3d

    reg = o3d.pipelines.registration
    log = []
    clouds = []
    for voxel, dist in scales:
        s, d = _open3d_cloud(src_pts, voxel), _open3d_cloud(dst_pts, voxel)
        clouds.append((s, d, dist))
        est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=dist / 2))
        res = reg.registration_icp(s, d, dist, T, est,
                                   reg.ICPConvergenceCriteria(1e-7, 1e-7, iterations))
        T = np.asarray(res.transformation)
        log.append({"voxel_mm": voxel, "fitness": float(res.fitness),
                    "rmse_mm": float(res.inlier_rmse)})
    s, d, dist = clouds[-1]
    est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=dist / 2))
    again = reg.registration_icp(s, d, dist, T, est,
                                 reg.ICPConvergenceCriteria(1e-7, 1e-7, iterations))
    T2 = np.asarray(again.transformation)
    return T2, float(again.fitness), float(again.inlier_rmse), log, transform_error(T2, T), \
        (len(s.points), len(d.points))


def _register_small_gicp(src_pts, dst_pts, T, scales, iterations=30):
    try:
        import small_gicp
    except ImportError:
        from kinfuse.errors import DependencyError

        raise DependencyError("the small_gicp ICP backend needs `pip install small_gicp`") from None
    log = []
    res = None
    for voxel, dist in scales:
        res = small_gicp.align(dst_pts, src_pts, init_T_target_source=T, registration_type="GICP",
                               downsampling_resolution=voxel, max_correspondence_distance=dist,
                               num_threads=1, max_iterations=iterations,
                               rotation_epsilon=np.radians(0.001), translation_epsilon=0.01)
        T = np.asarray(res.T_target_source)
        log.append({"voxel_mm": voxel, "converged": bool(res.converged),
                    "inliers": int(res.num_inliers)})
    voxel, dist = scales[-1]
    s, _ = small_gicp.preprocess_points(src_pts, downsampling_resolution=voxel)
    d, _ = small_gicp.preprocess_points(dst_pts, downsampling_resolution=voxel)
    again = small_gicp.align(dst_pts, src_pts, init_T_target_source=T, registration_type="GICP",
                             downsampling_resolution=voxel, max_correspondence_distance=dist,
                             num_threads=1, max_iterations=iterations)
    T2 = np.asarray(again.T_target_source)
    fitness, rmse = _overlap(np.asarray(s.points())[:, :3], np.asarray(d.points())[:, :3], T2,
                             dist)
    return T2, fitness, rmse, log, transform_error(T2, T), (s.size(), d.size())


def _overlap(src, dst, T, dist):
    """Open3D's fitness and inlier RMSE, for backends that do not report them."""
    from scipy.spatial import cKDTree

    moved = src @ T[:3, :3].T + T[:3, 3]
    d, _ = cKDTree(dst).query(moved, distance_upper_bound=dist)
    inl = np.isfinite(d)
    return float(inl.mean()) if len(inl) else 0.0, \
        float(np.sqrt(np.mean(d[inl] ** 2))) if inl.any() else float("nan")


def _prepare(points: np.ndarray, voxel: float, max_curvature: float = 0.02):
    """Voxel-downsampled points with normals, keeping only locally planar ones (edges and
    corners have ill-defined normals that bias point-to-plane ICP)."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)).voxel_down_sample(voxel)
    search = o3d.geometry.KDTreeSearchParamHybrid(radius=3 * voxel, max_nn=30)
    pc.estimate_normals(search)
    pc.estimate_covariances(search)
    ev = np.linalg.eigvalsh(np.asarray(pc.covariances))
    keep = ev[:, 0] / np.maximum(ev.sum(axis=1), 1e-12) < max_curvature
    return np.asarray(pc.points)[keep], np.asarray(pc.normals)[keep]


def floor_plane(points: np.ndarray, up_hint: np.ndarray):
    """(unit up normal, d) of the floor in a sensor's static depth, or None."""
    from kinfuse.calibrate.world import ransac_plane

    found = ransac_plane(points, up_hint)
    if found is None or found[2].sum() < 1000:
        return None
    return found[0], found[1]


def align_floors(T: np.ndarray, src_floor, dst_floor) -> np.ndarray:
    """T corrected so that src's floor lands exactly on dst's (the smallest rotation that
    brings the normals together, about the point under the source, then the height)."""
    from scipy.spatial.transform import Rotation

    n_s = T[:3, :3] @ src_floor[0]
    n_d = dst_floor[0]
    axis = np.cross(n_s, n_d)
    angle = np.arctan2(np.linalg.norm(axis), n_s @ n_d)
    Rc = Rotation.from_rotvec(axis / max(np.linalg.norm(axis), 1e-12) * angle).as_matrix()
    pivot = T[:3, 3]  # the source sensor's centre: keep it in place while tilting
    T1 = make_transform(Rc @ T[:3, :3], Rc @ (T[:3, 3] - pivot) + pivot)
    # src floor in dst: n_d . p + d' = 0 with d' = d_s - n_d . t (rotation maps n_s to n_d)
    d_prime = src_floor[1] - n_d @ T1[:3, 3]
    T1[:3, 3] += (d_prime - dst_floor[1]) * n_d
    return T1


def _yaw_xy_icp(src, dst, T, up, dist, iterations, T_prior=None):
    """Gauss-Newton over yaw (about `up`) and the horizontal position only, on vertical faces,
    with a weak prior toward `T_prior` (the floor-aligned skeleton pose) that only matters in
    directions the faces leave free (all shared faces parallel: position along them).
    Returns (T, fitness, rmse, n used, horizontal spread ratio, last step (deg, mm))."""
    from scipy.spatial import cKDTree
    from scipy.spatial.transform import Rotation

    sp, sn = src
    dp, dn = dst
    cos_v = np.cos(np.radians(VERTICAL_DEG))
    vs = np.abs(sn @ (T[:3, :3].T @ up)) < cos_v
    vd = np.abs(dn @ up) < cos_v
    sp, sn, dp, dn = sp[vs], sn[vs], dp[vd], dn[vd]
    if len(sp) < MIN_VERTICAL or len(dp) < MIN_VERTICAL:
        return T, 0.0, float("nan"), min(len(sp), len(dp)), 0.0, (np.inf, np.inf)
    e1 = np.cross(up, [1.0, 0, 0] if abs(up[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    tree = cKDTree(dp)
    cos_n = np.cos(np.radians(NORMAL_DEG))
    k = dist / 2.0
    T_prior = T if T_prior is None else T_prior
    prior = np.diag([1 / np.radians(PRIOR_YAW_DEG) ** 2, 1 / PRIOR_MM**2, 1 / PRIOR_MM**2])
    fitness, rmse, n_used, spread, step = 0.0, float("nan"), 0, 0.0, np.full(3, np.inf)
    for _ in range(iterations):
        p = sp @ T[:3, :3].T + T[:3, 3]
        n = sn @ T[:3, :3].T
        d, j = tree.query(p, distance_upper_bound=dist)
        ok = np.isfinite(d)
        fitness = float(ok.mean())
        j = j[ok]
        same = np.abs(np.sum(n[ok] * dn[j], axis=1)) >= cos_n
        pp, q, nq = p[ok][same], dp[j[same]], dn[j[same]]
        n_used = len(pp)
        if n_used < MIN_VERTICAL:
            break
        r = np.sum((pp - q) * nq, axis=1)
        w = np.where(np.abs(r) < k, (1 - (r / k) ** 2) ** 2, 0.0)
        inl = w > 0
        rmse = float(np.sqrt(np.mean(r[inl] ** 2))) if inl.any() else float("nan")
        c = pp.mean(axis=0)
        Jm = np.stack([np.cross(pp - c, nq) @ up, nq @ e1, nq @ e2], axis=1)
        sigma2 = max(rmse, 2.0) ** 2
        H = (Jm * w[:, None]).T @ Jm / sigma2
        g = (Jm * w[:, None]).T @ r / sigma2
        ev = np.linalg.eigvalsh(H[1:, 1:])
        spread = float(ev[0] / max(ev[1], 1e-12))
        D = T @ invert_transform(T_prior)  # deviation from the prior pose, about c
        yaw = np.arctan2(D[:3, :3] @ e1 @ e2, D[:3, :3] @ e1 @ e1)
        off = D[:3, :3] @ c + D[:3, 3] - c
        e = np.array([yaw, off @ e1, off @ e2])
        step = -np.linalg.solve(H + prior, g + prior @ e)
        dR = Rotation.from_rotvec(step[0] * up).as_matrix()
        S = make_transform(dR, c - dR @ c + step[1] * e1 + step[2] * e2)
        T = S @ T
        if abs(step[0]) < 1e-7 and np.hypot(step[1], step[2]) < 1e-2:
            break
    return T, fitness, rmse, n_used, spread, (float(np.degrees(abs(step[0]))),
                                              float(np.hypot(step[1], step[2])))


def _register_kinfuse(src_pts, dst_pts, T, scales, up, iterations=40):
    log = []
    res = (T, 0.0, float("nan"), 0, 0.0, (np.inf, np.inf))
    T_prior = T
    for voxel, dist in scales:
        src, dst = _prepare(src_pts, voxel), _prepare(dst_pts, voxel)
        res = _yaw_xy_icp(src, dst, T, up, dist, iterations, T_prior)
        T = res[0]
        log.append({"voxel_mm": voxel, "fitness": res[1], "rmse_mm": res[2],
                    "vertical_pairs": res[3], "spread": res[4]})
    return res, log


def refine_icp(src_pts: np.ndarray, dst_pts: np.ndarray, T_start: np.ndarray,
               src_floor=None, dst_floor=None, backend: str = "kinfuse",
               scales=SCALES_MM) -> IcpResult:
    """Refine `T_start` (dst <- src) on the two static clouds (see the module docstring).

    src_floor/dst_floor: (up normal, d) of each sensor's floor or None. Other backends
    ("open3d", "small_gicp") run a whole 6-DOF library registration instead, for comparison.
    """
    T_start = np.array(T_start, dtype=float)
    if len(src_pts) < MIN_POINTS or len(dst_pts) < MIN_POINTS:
        return IcpResult(T_start, False, src_points=len(src_pts), dst_points=len(dst_pts),
                         backend=backend,
                         reason=f"too few depth points near the person ({len(src_pts)} and "
                                f"{len(dst_pts)}, need {MIN_POINTS})")
    if backend != "kinfuse":
        T, fitness, rmse, log, (last_deg, last_mm), (ns, nd) = BACKENDS[backend](
            src_pts, dst_pts, T_start, ((40.0, 150.0), (20.0, 60.0), (10.0, 25.0)))
        res = IcpResult(T, True, T.copy(), fitness, rmse, ns, nd, backend=backend, scales=log)
        converged = last_deg <= 0.02 and last_mm <= 0.5
        return _judge(res, T_start, converged, last_deg, last_mm, fitness, rmse, None)
    T = T_start
    floors = src_floor is not None and dst_floor is not None
    if floors:
        tilt = np.degrees(np.arccos(np.clip((T[:3, :3] @ src_floor[0]) @ dst_floor[0], -1, 1)))
        floors = tilt <= FLOOR_TOLERANCE_DEG
    if not floors:
        return IcpResult(T_start, False, T_start.copy(), backend=backend,
                         reason="no common floor in the two sensors' depth to align on")
    T = align_floors(T, src_floor, dst_floor)
    (T_icp, fitness, rmse, n_used, spread, (last_deg, last_mm)), log = _register_kinfuse(
        src_pts, dst_pts, T, scales, dst_floor[0])
    res = IcpResult(T_icp, True, T_icp.copy(), fitness, rmse, n_used, len(dst_pts),
                    floor_aligned=True, backend=backend, scales=log)
    converged = last_deg <= CONVERGED_DEG and last_mm <= CONVERGED_MM
    reason = None
    if n_used < MIN_VERTICAL:
        reason = (f"only {n_used} correspondences on vertical faces seen by both (need "
                  f"{MIN_VERTICAL}); put a few boxes where both sensors see them")
    res = _judge(res, T_start, converged, last_deg, last_mm, fitness, rmse, reason)
    res.spread = spread
    if res.accepted and spread < MIN_SPREAD:
        res.note = ("the faces both sensors see all face one way: the position along them "
                    "comes from the skeletons; objects with faces at different angles help")
    if not res.accepted:
        res.T = T  # the floor alignment alone: roll, pitch and height from depth, rest skeleton
    return res


def _judge(res, T_start, converged, last_deg, last_mm, fitness, rmse, reason):
    res.moved_deg, res.moved_mm = transform_error(res.T, T_start)
    if reason:
        res.reason = reason
    elif not np.all(np.isfinite(res.T)):
        res.reason = "ICP diverged (non-finite transform)"
    elif not converged:
        res.reason = (f"ICP did not converge (last step still moved {last_deg:.3f} deg, "
                      f"{last_mm:.2f} mm)")
    elif fitness < MIN_FITNESS:
        res.reason = f"too little overlap between the clouds (fitness {fitness:.2f} < {MIN_FITNESS})"
    elif not rmse <= MAX_INLIER_RMSE_MM:
        res.reason = f"inlier RMSE {rmse:.1f} mm > {MAX_INLIER_RMSE_MM:.0f} mm"
    elif res.moved_deg > MAX_MOVE_DEG or res.moved_mm > MAX_MOVE_MM:
        res.reason = (f"ICP moved implausibly far from the skeleton result "
                      f"({res.moved_deg:.1f} deg, {res.moved_mm:.0f} mm)")
    if res.reason:
        res.accepted = False
        res.T = np.array(T_start, dtype=float)
    return res


BACKENDS = {"open3d": _register_open3d, "small_gicp": _register_small_gicp}


def skeleton_consistent(T_icp, T_skel, corr, weights) -> tuple[bool, float, float]:
    """Does the ICP pose explain the skeleton pairs about as well as the skeleton pose did?

    A cloud pair that lets ICP slide (floor only, one wall) shows up as a clearly worse joint
    residual. Returns (ok, rms under skeleton, rms under ICP), over the joints both report.
    """
    from kinfuse.calibrate.skeleton import residuals_mm

    w = weights > 0
    if not w.any():
        return True, float("nan"), float("nan")
    r_s = residuals_mm(T_skel, corr.src_mm, corr.dst_mm)[w]
    r_i = residuals_mm(T_icp, corr.src_mm, corr.dst_mm)[w]
    # Median-based: the skeleton pairs hold flips and outliers the fit had trimmed.
    ms, mi = float(np.median(r_s)), float(np.median(r_i))
    return mi <= 1.3 * ms + 5.0, ms, mi


def relative_pose(poses: dict, src: str, dst: str) -> np.ndarray:
    """dst <- src from two sensor_to_ref poses."""
    return invert_transform(poses[dst]) @ poses[src]
