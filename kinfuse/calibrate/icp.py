"""`--method icp`: the paper's refinement of the skeleton calibration (PAPER.md step 2).

Point clouds of both sensors from depth frames they took at the same instants, each cropped to
a ball around where that sensor saw the reference person at that instant (the floor beneath
them, the faces of objects placed near them, the person's front), registered by Open3D's
point-to-plane ICP from the skeleton result, in a couple of runs from coarse to fine
(correspondence radius and voxel size shrinking). The crop is the paper's fix for what it
observed with plain ICP: on whole clouds the floor points dominate, and ICP aligns the floor but
not the objects on it. Open3D is the field's standard registration; we use it as is.

Real time-of-flight depth is not the clean surface a simulator draws, and the clouds are
prepared for that:
- flying pixels: pixels whose footprint straddles a silhouette (person against the wall, a box
  edge) read a depth between foreground and background; every pixel at a depth discontinuity
  is dropped before unprojecting (clouds.trim_depth_edges);
- multipath: light bouncing between two surfaces makes concave corners and floor-wall junctions
  read too far; those points do not lie on either surface, so the point-to-plane residuals use
  a robust kernel (Tukey) that gives them no weight once they are farther than the noise;
- depth noise grows with distance (~1.5 mm + 1.5 mm/m^2 for the Azure Kinect): the clouds of
  all synchronised instants are stacked and voxel-averaged.

The result checks itself before it replaces the skeleton result: enough overlap (fitness), an
inlier RMSE the depth noise can explain, a last run that no longer moves (converged), a pose
plausibly close to the skeleton start, held-out instants (not used by ICP) that fit at least as
well as at the start, and joints that the ICP pose does not explain clearly worse. A result
failing any of these is not written: the pair keeps its skeleton result with a warning naming
the failed check.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from kinfuse.calibrate.clouds import SensorCloud, crop_frame, synchronised_frames, trim_depth_edges
from kinfuse.errors import FormatError, UsageError
from kinfuse.geometry import invert_transform, transform_error

CROP_RADIUS_MM = 1500.0  # around the person's pelvis: the floor within ~1.2 m of their feet
# (voxel mm, max correspondence distance mm) per run, coarse to fine: the skeleton start is
# within ~1 deg / 50 mm on real recordings (issue 9: 0.61 deg, 22.7 mm rms across sets), so
# the first run must reach that far; the last is a few depth-noise sigmas wide.
SCALES = ((40.0, 150.0), (20.0, 60.0), (15.0, 30.0))
ITERATIONS = 30
REPEAT_ITERATIONS = 10  # the finest run repeated from its result: what it still moves
HOLD_OUT_EVERY = 4  # every 4th synchronised instant is held out of the fit, to check it
MAX_INSTANTS = 16  # synchronised instants used (spread over the recording): ICP time ~ points
MIN_POINTS = 500
MIN_FITNESS = 0.3  # below, the two sensors share too little surface near the person
MAX_INLIER_RMSE_MM = 20.0  # Azure Kinect depth noise at 3-4 m is ~15 mm per frame
MAX_MOVE_DEG = 4.0  # farther than this from the skeleton start is implausible
MAX_MOVE_MM = 200.0
CONVERGED_DEG = 0.02  # the last run must have moved less than this
CONVERGED_MM = 1.0
HELD_OUT_SLACK_MM = 0.5  # held-out RMSE may rise by this (its own noise) and no more


@dataclass
class IcpResult:
    T: np.ndarray  # dst <- src: the ICP pose when accepted, else the skeleton start
    accepted: bool
    T_icp: np.ndarray | None = None  # what ICP reached, accepted or not
    fitness: float = 0.0
    inlier_rmse_mm: float = float("nan")
    src_points: int = 0
    dst_points: int = 0
    frames: int = 0  # synchronised instants used by the fit
    held_out_frames: int = 0
    held_out_rmse_mm: tuple = (float("nan"), float("nan"))  # (at the start, at the result)
    held_out_fitness: tuple = (float("nan"), float("nan"))
    moved_deg: float = 0.0
    moved_mm: float = 0.0
    reason: str = ""
    scales: list = field(default_factory=list)  # per run: voxel, distance, fitness, rmse
    floor_aligned: bool = False  # (the planes method's field; ICP never keeps a partial result)
    spread: float = float("nan")
    note: str = ""


def require_depth(sensors_in: dict) -> None:
    """Raise a one-line UsageError / FormatError naming the sensor when `--method icp` cannot
    have depth for every sensor: an MKV whose serial (or name) matches no body stream, a sensor
    without an MKV, an MKV recorded without depth."""
    with_bodies = sorted(n for n, s in sensors_in.items() if s.bodies is not None)
    for s in sensors_in.values():
        if s.bodies is None and s.depth is not None:
            raise UsageError(
                f"{s.depth.path}: its serial {s.serial or '?'} matches none of the body streams' "
                f"sensors ({', '.join(with_bodies)}); name it <sensor>.mkv after its body stream "
                "or keep the recorder's session.json beside it")
    for name, s in sensors_in.items():
        if s.depth is None:
            raise UsageError(f"sensor {name}: no MKV (depth) given for --method icp; add its "
                             "recording or use --method skeleton")
        if not s.depth.has_depth():
            raise FormatError(s.depth.path, "K4A_DEPTH_MODE",
                              f"sensor {name} was recorded without depth (no depth frames); "
                              "--method icp and planes need depth (record with a depth mode) "
                              "or use --method skeleton")


def instant_points(cloud: SensorCloud, k: int, radius_mm: float = CROP_RADIUS_MM) -> np.ndarray:
    """Depth frame k of the reference person's frames, edges trimmed, as points (sensor frame,
    mm) within `radius_mm` of where this sensor saw the person's pelvis then."""
    img = trim_depth_edges(cloud.person_depth[k])
    return crop_frame(cloud.to_points(img), cloud.person_pelvis_mm[k:k + 1], radius_mm)


def pair_clouds(src: SensorCloud, dst: SensorCloud, radius_mm: float = CROP_RADIUS_MM):
    """(fit src, fit dst, held-out src, held-out dst, instants fit, instants held out): the two
    sensors' cropped clouds of their synchronised instants, every HOLD_OUT_EVERY-th held out."""
    synced = synchronised_frames(src, dst)
    if len(synced) > MAX_INSTANTS:
        keep = np.linspace(0, len(synced) - 1, MAX_INSTANTS).round().astype(int)
        synced = [synced[i] for i in keep]
    fit, held = [], []
    for n, ik in enumerate(synced):
        (held if len(synced) >= HOLD_OUT_EVERY and n % HOLD_OUT_EVERY == HOLD_OUT_EVERY // 2
         else fit).append(ik)

    def stack(cloud, ks):
        parts = [instant_points(cloud, k, radius_mm) for k in ks]
        return np.concatenate(parts).astype(float) if parts else np.zeros((0, 3))

    return (stack(src, [i for i, _ in fit]), stack(dst, [k for _, k in fit]),
            stack(src, [i for i, _ in held]), stack(dst, [k for _, k in held]),
            len(fit), len(held))


def _cloud(points: np.ndarray, voxel_mm: float):
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)).voxel_down_sample(voxel_mm)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * voxel_mm, max_nn=30))
    pc.orient_normals_towards_camera_location(np.zeros(3))  # the sensor is the origin
    return pc


def register(src_mm: np.ndarray, dst_mm: np.ndarray, T_start: np.ndarray,
             scales=SCALES) -> tuple[np.ndarray, float, float, list, tuple[float, float]]:
    """Open3D point-to-plane ICP (Tukey kernel) in runs from coarse to fine, then the finest run
    once more from its own result: (T dst <- src, fitness, inlier RMSE mm, per-run log,
    (deg, mm) the repeated run still moved)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    T = np.array(T_start, float)
    log = []
    last = None
    fine = min(v for v, _ in scales)  # the stacked instants averaged once, then per run
    src_mm, dst_mm = (np.asarray(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
                                 .voxel_down_sample(fine).points) for P in (src_mm, dst_mm))
    made: dict = {}
    for n, (voxel, dist) in enumerate(list(scales) + [scales[-1]]):
        if voxel not in made:
            made[voxel] = _cloud(src_mm, voxel), _cloud(dst_mm, voxel)
        s, d = made[voxel]
        est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=dist / 2))
        repeat = n == len(scales)
        criteria = reg.ICPConvergenceCriteria(1e-7, 1e-7,
                                              REPEAT_ITERATIONS if repeat else ITERATIONS)
        res = reg.registration_icp(s, d, dist, T, est, criteria)
        T_new = np.asarray(res.transformation).copy()
        if repeat:
            last = transform_error(T_new, T)
        T = T_new
        log.append({"voxel_mm": voxel, "max_mm": dist, "fitness": round(float(res.fitness), 4),
                    "rmse_mm": round(float(res.inlier_rmse), 3)})
    return T, float(res.fitness), float(res.inlier_rmse), log, last


def evaluate(src_mm: np.ndarray, dst_mm: np.ndarray, T: np.ndarray,
             voxel_mm: float = SCALES[-1][0], dist_mm: float = SCALES[-1][1]):
    """(fitness, inlier RMSE mm) of src moved by T against dst (Open3D's definitions)."""
    import open3d as o3d

    s, d = _cloud(src_mm, voxel_mm), _cloud(dst_mm, voxel_mm)
    r = o3d.pipelines.registration.evaluate_registration(s, d, dist_mm, T)
    return float(r.fitness), float(r.inlier_rmse)


def refine_icp(src: SensorCloud, dst: SensorCloud, T_start: np.ndarray,
               radius_mm: float = CROP_RADIUS_MM, scales=SCALES) -> IcpResult:
    """The paper's ICP of one pair (dst <- src) from the skeleton start, checked (module
    docstring). A rejected result keeps T_start and says why in `reason`."""
    T_start = np.array(T_start, float)
    sp, dp, hs, hd, n_fit, n_held = pair_clouds(src, dst, radius_mm)
    res = IcpResult(T_start.copy(), False, src_points=len(sp), dst_points=len(dp), frames=n_fit,
                    held_out_frames=n_held)
    if len(sp) < MIN_POINTS or len(dp) < MIN_POINTS:
        res.reason = (f"too few depth points near the reference person at instants both "
                      f"sensors captured ({len(sp)} and {len(dp)}, need {MIN_POINTS})")
        return res
    T, fitness, rmse, log, (last_deg, last_mm) = register(sp, dp, T_start, scales)
    res.T_icp, res.fitness, res.inlier_rmse_mm, res.scales = T, fitness, rmse, log
    res.moved_deg, res.moved_mm = transform_error(T, T_start)
    if n_held and len(hs) >= MIN_POINTS and len(hd) >= MIN_POINTS:
        f0, r0 = evaluate(hs, hd, T_start)
        f1, r1 = evaluate(hs, hd, T)
        res.held_out_fitness, res.held_out_rmse_mm = (f0, f1), (r0, r1)
    if not np.all(np.isfinite(T)):
        res.reason = "ICP diverged (non-finite transform)"
    elif last_deg > CONVERGED_DEG or last_mm > CONVERGED_MM:
        res.reason = (f"ICP did not converge (its last run still moved {last_deg:.3f} deg, "
                      f"{last_mm:.2f} mm)")
    elif fitness < MIN_FITNESS:
        res.reason = (f"too little shared surface near the reference person (ICP fitness "
                      f"{fitness:.2f} < {MIN_FITNESS}); have them stand near objects both "
                      "sensors see")
    elif not rmse <= MAX_INLIER_RMSE_MM:
        res.reason = f"ICP inlier RMSE {rmse:.1f} mm > {MAX_INLIER_RMSE_MM:.0f} mm"
    elif res.moved_deg > MAX_MOVE_DEG or res.moved_mm > MAX_MOVE_MM:
        res.reason = (f"ICP moved implausibly far from the skeleton result "
                      f"({res.moved_deg:.1f} deg, {res.moved_mm:.0f} mm)")
    elif np.isfinite(res.held_out_rmse_mm[1]) and (
            res.held_out_rmse_mm[1] > res.held_out_rmse_mm[0] + HELD_OUT_SLACK_MM
            or res.held_out_fitness[1] < res.held_out_fitness[0] - 0.02):
        res.reason = (f"the ICP pose fits the held-out instants worse than the skeleton pose "
                      f"(RMSE {res.held_out_rmse_mm[1]:.1f} vs {res.held_out_rmse_mm[0]:.1f} mm, "
                      f"fitness {res.held_out_fitness[1]:.2f} vs {res.held_out_fitness[0]:.2f})")
    else:
        res.accepted, res.T = True, T.copy()
    return res


def icp_edge(e, res: IcpResult):
    """The pose-graph edge of an accepted ICP result, in place of the pair's skeleton edge
    (the paper refines the skeleton result; it does not average with it).

    Its uncertainty is the skeleton edge's: nothing in the ICP's own figures bounds its error.
    Its residuals are of nearest-point pairs, whose errors are shared by neighbouring points
    and biased on a round body seen from two sides, and on real-like depth its objective is
    lower at its own result than at the true pose (api.AUTO_DEPTH_METHOD); floor and faces in
    line leave it a direction to slide along, where it keeps the skeleton's error (sample_data:
    31.8 mm off where the skeleton was 32.7). The inlier-RMSE formula this replaced said 0.9 mm
    there."""
    from kinfuse.calibrate.estimate import PairEstimate

    return PairEstimate(e.src, e.dst, res.T, "icp", frames_used=res.frames,
                        points_used=res.src_points, residual_rms_mm=res.inlier_rmse_mm,
                        rot_sigma_deg=e.rot_sigma_deg, trans_sigma_mm=e.trans_sigma_mm,
                        info=dict(e.info), information=e.information)


def refine_pairs(edges, poses: dict, clouds: dict, corrs: dict, progress=None):
    """ICP of every skeleton edge from the current poses (sensor_to_ref). Returns (results per
    (src, dst), the edges with accepted ICP results in place of the skeleton ones, warnings)."""
    progress = progress or (lambda *a, **k: None)
    results, out, notes = {}, [], []
    for k, e in enumerate(edges):
        progress(k, len(edges), f"ICP {e.src}->{e.dst}")
        start = relative_pose(poses, e.src, e.dst)
        res = refine_icp(clouds[e.src], clouds[e.dst], start)
        if res.accepted:
            corr = corrs[(e.src, e.dst)]
            ok, rs, ri = skeleton_consistent(res.T, start, corr, corr.joint_weights())
            if not ok:
                res.accepted, res.T = False, start
                res.reason = (f"ICP result contradicts the skeletons (median joint residual "
                              f"{ri:.0f} mm vs {rs:.0f} mm at the start)")
        results[(e.src, e.dst)] = res
        if res.accepted:
            out.append(icp_edge(e, res))
        else:
            out.append(e)
            notes.append(f"{e.src}->{e.dst}: kept the skeleton result: {res.reason}")
    return results, out, notes


def skeleton_consistent(T_icp, T_skel, corr, weights) -> tuple[bool, float, float]:
    """Does the refined pose explain the skeleton pairs about as well as the skeleton pose did?

    A cloud pair that lets the refinement slide (floor only, one wall) shows up as a clearly
    worse joint residual. Returns (ok, rms under skeleton, rms under the refinement), over the
    joints both report.
    """
    from kinfuse.calibrate.fit import residuals_mm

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
