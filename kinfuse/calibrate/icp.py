"""ICP refinement of a pair's skeleton transform on depth point clouds (the paper's final method).

Plain ICP on whole frames aligns the floor and little else, because floor points dominate. As in
the paper, only points near the reference person are kept (the floor beneath them, calibration
objects they stand beside, their front), taken from depth frames the two sensors captured at the
same instant so that the person is in the same place in both clouds. The refinement runs
coarse-to-fine point-to-plane ICP (Open3D; small_gicp's GICP is the measured alternative, see
benchmarks/bench_calibrate.py) and is accepted only if it converged with enough inlier overlap,
stayed plausibly close to the skeleton start and does not contradict the skeletons.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from kinfuse.geometry import invert_transform, transform_error

CROP_RADIUS_MM = 1500.0  # around the reference person's pelvis
SYNC_TOLERANCE_USEC = 20_000  # depth frames of two sensors closer than this are "the same instant"
BODY_CLEARANCE_MM = 200.0  # unsynchronised frames: drop points this close to the moving person
SCALES_MM = ((40.0, 150.0), (20.0, 60.0), (10.0, 25.0))  # (voxel, max correspondence distance)
MIN_FITNESS = 0.25  # share of source points with a correspondence at the finest scale
MAX_INLIER_RMSE_MM = 20.0
MAX_MOVE_DEG = 4.0  # farther than this from the skeleton start is implausible
MAX_MOVE_MM = 200.0
CONVERGED_DEG = 0.02  # one more pass at the finest scale must move less than this
CONVERGED_MM = 0.5
MIN_POINTS = 500


@dataclass
class SensorCloud:
    """Cropped depth points of one sensor, per frame, in its own depth camera frame (mm)."""

    sensor: str
    t_usec: np.ndarray  # (K,)
    points: list  # K arrays (M_k, 3) float32
    body_points: list  # K arrays: the person's joints at that instant (for clearance), (J, 3)

    @property
    def n_points(self) -> int:
        return int(sum(len(p) for p in self.points))


@dataclass
class IcpResult:
    T: np.ndarray  # dst <- src, the refined transform (or the start when rejected)
    accepted: bool
    fitness: float = 0.0
    inlier_rmse_mm: float = float("nan")
    src_points: int = 0
    dst_points: int = 0
    frames: int = 0
    moved_deg: float = 0.0
    moved_mm: float = 0.0
    synchronised: bool = True
    backend: str = "open3d"
    reason: str = ""
    scales: list = field(default_factory=list)  # per scale: voxel, fitness, rmse


def crop_frame(points_mm: np.ndarray, centres_mm: np.ndarray,
               radius_mm: float = CROP_RADIUS_MM) -> np.ndarray:
    """Points within `radius_mm` of any of the centres (K, 3) (the people's pelvises)."""
    keep = np.zeros(len(points_mm), bool)
    for c in np.atleast_2d(centres_mm):
        keep |= np.sum((points_mm - c) ** 2, axis=1) <= radius_mm * radius_mm
    return points_mm[keep]


def _clear_of_body(points: np.ndarray, joints: np.ndarray, clearance_mm: float) -> np.ndarray:
    from scipy.spatial import cKDTree

    if len(points) == 0 or len(joints) == 0:
        return points
    d, _ = cKDTree(joints).query(points, distance_upper_bound=clearance_mm)
    return points[~np.isfinite(d)]


def pair_clouds(src: SensorCloud, dst: SensorCloud, tolerance_usec: int = SYNC_TOLERANCE_USEC):
    """Stack the clouds of the two sensors for ICP: frames taken at the same instant when there
    are such, else every frame without the moving person. Returns (src_pts, dst_pts, frames,
    synchronised)."""
    if len(src.t_usec) and len(dst.t_usec):
        j = np.clip(np.searchsorted(dst.t_usec, src.t_usec), 1, len(dst.t_usec) - 1) \
            if len(dst.t_usec) > 1 else np.zeros(len(src.t_usec), int)
        cand = np.stack([j - 1, j], axis=1) if len(dst.t_usec) > 1 else j[:, None]
        dt = np.abs(dst.t_usec[cand] - src.t_usec[:, None])
        k = cand[np.arange(len(cand)), np.argmin(dt, axis=1)]
        ok = np.abs(dst.t_usec[k] - src.t_usec) <= tolerance_usec
        if ok.sum() >= 1:
            si = np.nonzero(ok)[0]
            _, first = np.unique(k[si], return_index=True)  # one source frame per target frame
            si = si[first]
            sp = np.concatenate([src.points[i] for i in si])
            dp = np.concatenate([dst.points[k[i]] for i in si])
            return sp.astype(float), dp.astype(float), len(si), True
    sp = np.concatenate([_clear_of_body(p, b, BODY_CLEARANCE_MM)
                         for p, b in zip(src.points, src.body_points, strict=True)] or
                        [np.zeros((0, 3))])
    dp = np.concatenate([_clear_of_body(p, b, BODY_CLEARANCE_MM)
                         for p, b in zip(dst.points, dst.body_points, strict=True)] or
                        [np.zeros((0, 3))])
    return sp.astype(float), dp.astype(float), min(len(src.points), len(dst.points)), False


# --- backends ------------------------------------------------------------------------------------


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


BACKENDS = {"open3d": _register_open3d, "small_gicp": _register_small_gicp}


def refine_icp(src_pts: np.ndarray, dst_pts: np.ndarray, T_start: np.ndarray,
               backend: str = "open3d", scales=SCALES_MM) -> IcpResult:
    """Coarse-to-fine ICP of src onto dst from `T_start` (dst <- src), with acceptance checks."""
    if len(src_pts) < MIN_POINTS or len(dst_pts) < MIN_POINTS:
        return IcpResult(T_start, False, src_points=len(src_pts), dst_points=len(dst_pts),
                         backend=backend,
                         reason=f"too few depth points near the person ({len(src_pts)} and "
                                f"{len(dst_pts)}, need {MIN_POINTS})")
    T, fitness, rmse, log, (last_deg, last_mm), (ns, nd) = BACKENDS[backend](
        src_pts, dst_pts, np.array(T_start, dtype=float), scales)
    moved_deg, moved_mm = transform_error(T, T_start)
    res = IcpResult(T, True, fitness, rmse, ns, nd, moved_deg=moved_deg, moved_mm=moved_mm,
                    backend=backend, scales=log)
    if not np.all(np.isfinite(T)):
        res.reason = "ICP diverged (non-finite transform)"
    elif last_deg > CONVERGED_DEG or last_mm > CONVERGED_MM:
        res.reason = (f"ICP did not converge (last pass still moved {last_deg:.3f} deg, "
                      f"{last_mm:.2f} mm)")
    elif fitness < MIN_FITNESS:
        res.reason = f"too little overlap between the clouds (fitness {fitness:.2f} < {MIN_FITNESS})"
    elif not rmse <= MAX_INLIER_RMSE_MM:
        res.reason = f"inlier RMSE {rmse:.1f} mm > {MAX_INLIER_RMSE_MM:.0f} mm"
    elif moved_deg > MAX_MOVE_DEG or moved_mm > MAX_MOVE_MM:
        res.reason = (f"ICP moved implausibly far from the skeleton result ({moved_deg:.1f} deg, "
                      f"{moved_mm:.0f} mm)")
    if res.reason:
        res.accepted = False
        res.T = np.array(T_start, dtype=float)
    return res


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
