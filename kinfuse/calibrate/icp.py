"""Depth refinement of a pair's skeleton transform (the paper's ICP step), and its inputs.

The paper refines the skeleton result by ICP on the clouds near the reference person. Measured
on the simulated set-ups (benchmarks/bench_calibrate.py), nearest-point ICP (Open3D
point-to-plane, small_gicp GICP, and our own earlier yaw/position point-to-plane) is biased by a
few tenths of a degree: floor points dominate, estimated normals are tilted by depth noise, and
two sensors rarely see the same patch of a wall (depth range). So the refinement works on what
the depth actually holds, each part with an honest uncertainty (planes.py):
1. each sensor's floor (RANSAC on its static depth): roll, pitch and height;
2. vertical planar faces (walls, box sides) found in each sensor's static depth and matched
   between the two as infinite planes: yaw and the position across the faces, even when the two
   saw different parts of a wall;
3. the reference person as both sensors saw them at the same instant (and people who stood still
   long enough to be in the static depth): point-to-plane on their body surfaces, translation
   only, where both sensors see the surface squarely.
One Gauss-Newton on SE(3) over these (and a weak pull to the start) gives the pair's pose; the
faces and people alone give the pose-graph edge (their 6x6 information), the floors go to the
graph as floor factors, and the skeleton edge stays beside it, so directions that no face fixes
(faces all facing one way, as with boxes in a line) come from the skeletons, weighted by how
well each is known. Static depth is the temporal median of each sensor's depth frames (noise /
~sqrt(N), moving people vanish). The result is accepted only if it converged, stayed plausibly
close to the skeleton start and does not contradict the skeletons; otherwise the floor
alignment alone is kept (roll, pitch, height), or the skeleton result when there is no floor.
The library backends (open3d, small_gicp) stay for the comparison in the benchmark.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from kinfuse.geometry import invert_transform, make_transform, transform_error

CROP_RADIUS_MM = 2000.0  # around the reference person's pelvis positions
MIN_FITNESS = 0.05  # share of source points with a correspondence (library backends)
MAX_INLIER_RMSE_MM = 20.0
MAX_MOVE_DEG = 4.0  # farther than this from the skeleton start is implausible
MAX_MOVE_MM = 200.0
CONVERGED_DEG = 0.01  # the last Gauss-Newton step must be smaller than this
CONVERGED_MM = 0.3
MIN_POINTS = 500
MIN_PERSON_POINTS = 300  # with no shared face, the people must give at least this many pairs
MIN_SPREAD = 0.15  # weaker horizontal direction / stronger the faces fix: below, say so
MIN_FLOOR_TILT_DEG = 0.02  # a floor plane is never taken as better than this (measured: 0.02 rms)
MIN_FLOOR_MM = 0.5  # ... and this (real depth has systematic errors of this order)
FLOOR_TOLERANCE_DEG = 10.0  # a sensor's floor must be within this of the skeleton's up


@dataclass
class SensorCloud:
    """One sensor's static depth, in its own depth camera frame (mm)."""

    sensor: str
    points: np.ndarray  # (M, 3) float32, cropped around the reference person
    full: np.ndarray  # (K, 3) float32, the whole static scene (for the floor)
    frames: int = 0
    # the reference person per depth frame: times (K,), the depth images (every DEPTH_STRIDE-th
    # pixel, as `static_depth`), their pelvis (K, 3); `to_points(image)` unprojects an image
    person_t_usec: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    person_depth: list = field(default_factory=list, repr=False)
    person_pelvis_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    static_depth: np.ndarray | None = field(default=None, repr=False)
    to_points: object = None
    person_cache: dict = field(default_factory=dict, repr=False)
    # static points of people who stood still long enough to be in the static depth
    standing: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))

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
    # the vertical faces' own measurement for the pose graph: T_faces with its 6x6 information
    # (graph.INFORMATION_CONVENTION); None for the library backends
    information: np.ndarray | None = None
    T_faces: np.ndarray | None = None
    faces: int = 0  # vertical faces matched
    person_points: int = 0  # points of people seen by both at once that were used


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


STILL_MM = 40.0  # a person whose pelvis moved less than this between frames stood still
MIN_STILL_FRAMES = 3


def _person_points(cloud: SensorCloud, frames: list[int]) -> np.ndarray:
    """The person in some of a sensor's depth frames: one frame as it is, or the temporal median
    of frames in which they stood still (depth noise / ~sqrt(n): noisy points bias the normals
    and the nearest-point pairs of a round body)."""
    key = tuple(frames)
    cache = cloud.person_cache
    if key not in cache:  # a sensor's frames serve every pair it is in
        if len(frames) == 1:
            img = cloud.person_depth[frames[0]]
        else:  # where the person stood still every frame is valid: a plain median does
            img = np.median(np.stack([cloud.person_depth[k] for k in frames]), axis=0)
        fg = foreground_depth(img, cloud.static_depth, stride=1)
        pts = cloud.to_points(fg)
        cache[key] = crop_frame(pts, cloud.person_pelvis_mm[frames], PERSON_RADIUS_MM)
    return cache[key]


def synchronised_person(src: SensorCloud, dst: SensorCloud,
                        tolerance_usec: int = SYNC_TOLERANCE_USEC):
    """The reference person from depth frames both sensors took at the same instant (the same
    physical surfaces in both), stacked: stretches where they stood still in both as one
    temporal median each, the other frames one by one. Returns (src points, dst points,
    number of synchronised frames)."""
    empty = np.zeros((0, 3))
    if not len(src.person_t_usec) or not len(dst.person_t_usec) or src.to_points is None:
        return empty, empty, 0
    j = np.searchsorted(dst.person_t_usec, src.person_t_usec)
    synced, used = [], set()
    for i, t in enumerate(src.person_t_usec):
        cand = [k for k in (j[i] - 1, j[i]) if 0 <= k < len(dst.person_t_usec)]
        if not cand:
            continue
        k = min(cand, key=lambda k: abs(int(dst.person_t_usec[k]) - int(t)))
        if abs(int(dst.person_t_usec[k]) - int(t)) <= tolerance_usec and k not in used:
            used.add(k)
            synced.append((i, k))
    if not synced:
        return empty, empty, 0
    groups = [[synced[0]]]
    for i, k in synced[1:]:
        i0, k0 = groups[-1][0]
        still = (np.linalg.norm(src.person_pelvis_mm[i] - src.person_pelvis_mm[i0]) < STILL_MM
                 and np.linalg.norm(dst.person_pelvis_mm[k] - dst.person_pelvis_mm[k0])
                 < STILL_MM)
        if still:
            groups[-1].append((i, k))
        else:
            groups.append([(i, k)])
    sp, dp = [], []
    for g in groups:
        parts = [g] if len(g) >= MIN_STILL_FRAMES else [[f] for f in g]
        for part in parts:
            sp.append(_person_points(src, [i for i, _ in part]))
            dp.append(_person_points(dst, [k for _, k in part]))
    return np.concatenate(sp).astype(float), np.concatenate(dp).astype(float), len(synced)


STANDING_RADIUS_MM = 400.0  # horizontally around where someone stood: their body


def crop_standing(points_mm: np.ndarray, standing_mm: np.ndarray, up: np.ndarray,
                  radius_mm: float = STANDING_RADIUS_MM) -> np.ndarray:
    """Points within `radius_mm` horizontally of where people stood (their static bodies)."""
    from scipy.spatial import cKDTree

    if len(points_mm) == 0 or len(standing_mm) == 0:
        return points_mm[:0]
    up = np.asarray(up, float) / np.linalg.norm(up)
    flat = lambda X: X - np.outer(X @ up, up)  # noqa: E731
    d, _ = cKDTree(flat(np.asarray(standing_mm, float))).query(
        flat(np.asarray(points_mm, float)), distance_upper_bound=radius_mm)
    return points_mm[np.isfinite(d)]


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


def floor_plane(points: np.ndarray, up_hint: np.ndarray):
    """(unit up normal, d) of the floor in a sensor's static depth, or None."""
    obs = floor_observation("", points, up_hint)
    return None if obs is None else (obs.normal, obs.d_mm)


def floor_observation(sensor: str, points: np.ndarray, up_hint: np.ndarray):
    """The floor plane of a sensor's static depth with its uncertainty (a pose-graph floor
    factor, graph.FloorObservation), or None."""
    from kinfuse.calibrate.planes import Plane
    from kinfuse.calibrate.world import ransac_plane

    found = ransac_plane(points, up_hint)
    if found is None or found[2].sum() < 1000:
        return None
    P = np.asarray(points, float)
    # depth noise grows with the square of the distance: far floor points weigh less, and
    # each point is an inlier within 3 of its own sigmas (the foot of a wall or box, within
    # the RANSAC band, tilts an unweighted fit by a few hundredths of a degree)
    sigma = 1.5 + 1.5 * (np.linalg.norm(P, axis=1) / 1000.0) ** 2
    n, d = found[0], found[1]
    inl = found[2]
    for _ in range(3):
        pl = Plane.from_points(P[inl], n, sensor, weights=1.0 / sigma[inl] ** 2)
        n, d = pl.normal, pl.d_mm
        scale = np.sqrt(np.mean(((P[inl] @ n + d) / sigma[inl]) ** 2))
        inl = np.abs(P @ n + d) < np.maximum(3.0 * scale * sigma, 2.0)
        if inl.sum() < 1000:
            return None
    return Plane.from_points(P[inl], n, sensor, min_tilt_deg=MIN_FLOOR_TILT_DEG,
                             min_offset_mm=MIN_FLOOR_MM, weights=1.0 / sigma[inl] ** 2)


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


def as_plane(floor, sensor: str = ""):
    """A floor given as planes.Plane or as an (up normal, d) pair (then with the default
    floor uncertainty)."""
    from kinfuse.calibrate.planes import Plane, tangents

    if floor is None or isinstance(floor, Plane):
        return floor
    n, d = np.asarray(floor[0], float), float(floor[1])
    tilt = np.eye(2) * np.radians(MIN_FLOOR_TILT_DEG) ** 2
    return Plane(n, d, -d * n, tangents(n), tilt, MIN_FLOOR_MM, 0, float("nan"), sensor)


def refine_icp(src_pts: np.ndarray, dst_pts: np.ndarray, T_start: np.ndarray,
               src_floor=None, dst_floor=None, backend: str = "kinfuse",
               src_planes=None, dst_planes=None, src_person=None, dst_person=None,
               surfaces=None) -> IcpResult:
    """Refine `T_start` (dst <- src) on the two static clouds (see the module docstring).

    src_floor/dst_floor: each sensor's floor (planes.Plane or (up normal, d)) or None;
    src_planes/dst_planes: their vertical faces (planes.vertical_planes; found in the clouds
    when not given); src_person/dst_person: points of people both saw at the same instants
    (or `surfaces`, a planes.Surfaces built from them earlier). Other backends ("open3d", "small_gicp") run a whole 6-DOF library
    registration of the clouds instead, for comparison.
    """
    from kinfuse.calibrate.planes import Surfaces, align_planes, vertical_planes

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
    src_floor, dst_floor = as_plane(src_floor), as_plane(dst_floor)
    floors = src_floor is not None and dst_floor is not None
    if floors:
        tilt = np.degrees(np.arccos(np.clip((T_start[:3, :3] @ src_floor.normal)
                                            @ dst_floor.normal, -1, 1)))
        floors = tilt <= FLOOR_TOLERANCE_DEG
    if not floors:
        return IcpResult(T_start, False, T_start.copy(), backend=backend,
                         reason="no common floor in the two sensors' depth to align on")
    if src_planes is None:
        src_planes = vertical_planes(src_pts, src_floor.normal)
    if dst_planes is None:
        dst_planes = vertical_planes(dst_pts, dst_floor.normal)
    T_floor = align_floors(T_start, (src_floor.normal, src_floor.d_mm),
                           (dst_floor.normal, dst_floor.d_mm))
    if (surfaces is None and src_person is not None and dst_person is not None
            and len(src_person) and len(dst_person)):
        surfaces = Surfaces(src_person, dst_person)
    fit = align_planes(src_planes, dst_planes, T_floor, src_floor, dst_floor,
                       surfaces=surfaces)
    res = IcpResult(fit.T, True, fit.T.copy(), fit.fitness, fit.rmse_mm, fit.src_points,
                    sum(p.n_points for p in dst_planes), floor_aligned=True, backend=backend,
                    information=fit.information, spread=fit.spread)
    res.T_faces = fit.T_faces
    res.faces = len(fit.matches)
    last_deg, last_mm = fit.last_step
    converged = last_deg <= CONVERGED_DEG and last_mm <= CONVERGED_MM
    reason = None
    res.person_points = surfaces.n_used if surfaces is not None else 0
    if not fit.matches and res.person_points < MIN_PERSON_POINTS:
        reason = ("no vertical face (wall, box side) seen by both; put a few boxes where both "
                  "sensors see them")
    res = _judge(res, T_start, converged, last_deg, last_mm, 1.0 if reason is None else 0.0,
                 fit.rmse_mm, reason)
    if res.accepted and fit.spread < MIN_SPREAD:
        res.note = ("the faces both sensors see all face one way: the position along them "
                    "rests on the skeletons and on people both saw at once; objects with faces "
                    "at different angles help")
    if not res.accepted:
        res.T = T_floor  # the floor alignment alone: roll, pitch and height from depth
        res.information = None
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
