"""`calibrate()`: inputs -> per-pair estimates -> pose graph -> world frame -> extrinsics."""

from __future__ import annotations

import functools
import logging
import time

import numpy as np

from kinfuse.calibrate import graph
from kinfuse.calibrate import icp as paper_icp
from kinfuse.calibrate.clouds import (
    CROP_RADIUS_MM,
    SensorCloud,
    crop_frame,
    crop_standing,
    static_depth,
    synchronised_person,
)
from kinfuse.calibrate.diagnostics import pair_rows, sensor_diagnostics
from kinfuse.calibrate.estimate import PairEstimate
from kinfuse.calibrate.icp import relative_pose, skeleton_consistent
from kinfuse.calibrate.pairs import skeleton_pairs
from kinfuse.calibrate.planes import (
    FLOOR_TOLERANCE_DEG,
    floor_observation,
    refine_planes,
    vertical_planes,
)
from kinfuse.calibrate.result import CalibrationResult
from kinfuse.calibrate.selfcheck import check_loops
from kinfuse.calibrate.sources import SensorInput, apply_time_offsets, sensor_inputs
from kinfuse.calibrate.uncertainty import methods_apart
from kinfuse.calibrate.world import spine_up, world_transform
from kinfuse.errors import CalibrationError, UsageError
from kinfuse.geometry import invert_transform
from kinfuse.io.extrinsics import Extrinsics
from kinfuse.skeleton import Confidence

_log = logging.getLogger(__name__)  # -v: each stage and its figures

METHODS = ("auto", "skeleton", "skeleton-average", "icp", "planes", "checkerboard", "manual")
WORLDS = ("floor", "sensor")
# What `auto` runs when every sensor has depth: the refinement benchmarks/bench_icp.py found no
# worse on every scene it measured (figures: benchmarks/RESULTS.md). planes, because on the
# simulated rigs the paper's ICP stayed at the skeleton's accuracy or was refused (walk), while
# planes cut the translation error several times: nearest-point pairs on a body seen from two
# sides and on ~15 mm/frame depth noise at 3 m pull ICP off the truth (its objective is lower at
# its own result than at the true pose), and floor + faces in line leave it a direction to
# slide along; matched infinite planes and their covariances do not depend on seeing the same
# patch. ICP stays selectable (`--method icp`), and wins on clean, low-noise depth (tests).
AUTO_DEPTH_METHOD = "planes"
DEPTH_STRIDE = 2  # every other row and column: 4x fewer points, still ~5 mm spacing at 3 m
MAX_DEPTH_FRAMES = 40  # per sensor; spread over the recording
MIN_DEPTH_GAP_USEC = 200_000
ICP_ROUNDS = 2
MAX_FLOOR_HEIGHT_MM = 150.0  # a sensor's floor this far from the reference's is another plane


def calibrate(inputs, method: str = "auto", reference: str | None = None, world: str = "floor",
              body=None, report=None, progress=None, output=None, board=(9, 6),
              square_mm: float | None = None,
              time_offsets: dict[str, int] | None = None) -> CalibrationResult:
    """Calibrate every sensor of `inputs` into one world frame.

    inputs: paths (body streams, MKV recordings, capture MCAPs, or session directories written
    by `kinfuse record`; grouped by sensor, see kinfuse.calibrate.sources) or already built
    SensorInput objects; for `manual`, one poses file.
    method: auto (AUTO_DEPTH_METHOD when every sensor has depth, else skeleton) | skeleton |
    skeleton-average |
    icp (the paper's ICP on depth cropped around the person, calibrate/icp.py) | planes
    (kinfuse's floor + matched planar faces, calibrate/planes.py) | checkerboard | manual. reference: the sensor whose frame anchors the world (default:
    the first sensor given). world: floor (z up, origin on the floor under the reference) or
    sensor (the reference's frame). body: the reference person's body id in the reference
    sensor, or {sensor: body id}. report: a PNG path for the calibration picture. output: where
    to write the extrinsics JSON (only when calibration succeeded). progress(done, total, note).
    board / square_mm: checkerboard inner corners and square size. time_offsets: {sensor:
    usec} added to that sensor's timestamps instead of its stream header's offset (as
    `fuse --time-offset`). Raises CalibrationError (nothing written)
    when the inputs cannot give trustworthy extrinsics, saying what to record instead.
    """
    t0 = time.perf_counter()
    if method not in METHODS:
        raise UsageError(f"unknown method {method!r} (expected one of {', '.join(METHODS)})")
    if world not in WORLDS:
        raise UsageError(f"unknown world frame {world!r} (expected floor or sensor)")
    progress = progress or (lambda *a, **k: None)
    if method == "manual":
        from kinfuse.calibrate.manual import calibrate_manual

        result = calibrate_manual(inputs, reference)
    elif method == "checkerboard":
        from kinfuse.calibrate.checkerboard import calibrate_checkerboard

        result = calibrate_checkerboard(inputs, reference, board, square_mm, world, progress)
    else:
        result = _calibrate_bodies(inputs, method, reference, world, body, progress,
                                   want_report=report is not None,
                                   time_offsets=time_offsets or {})
    result.seconds = time.perf_counter() - t0
    if report is not None:
        from kinfuse.calibrate.report import draw_report

        draw_report(result, report)
        result.report = str(report)
    if output is not None:
        result.write(output)
    return result


def _body_filter(body, reference: str) -> dict[str, int]:
    if body is None:
        return {}
    if isinstance(body, dict):
        return {str(k): int(v) for k, v in body.items()}
    return {reference: int(body)}


def _calibrate_bodies(inputs, method, reference, world, body, progress, want_report,
                      time_offsets) -> CalibrationResult:
    sensors_in = sensor_inputs(inputs, progress)
    apply_time_offsets(sensors_in, time_offsets)
    names = list(sensors_in)
    if len(names) < 2:
        raise CalibrationError(f"only one sensor in the inputs ({', '.join(names) or 'none'}); "
                               "calibration needs the streams of two or more sensors")
    reference = reference or names[0]
    if reference not in sensors_in:
        raise UsageError(f"reference sensor {reference!r} is not among the inputs "
                         f"({', '.join(names)})")
    if method in ("icp", "planes"):
        paper_icp.require_depth(sensors_in)
    for s in sensors_in.values():
        if s.bodies is None:
            raise CalibrationError(
                f"sensor {s.sensor}: no body stream given (only {s.depth.path if s.depth else '?'})"
                f"; add its .bodies.jsonl (skeleton and ICP calibration start from the skeletons)")
    has_depth = all(s.depth is not None and s.depth.has_depth() for s in sensors_in.values())
    if method == "auto":
        method = AUTO_DEPTH_METHOD if has_depth else "skeleton"
    warnings = [w for s in sensors_in.values() for w in s.warnings]
    bodies = {s: v.bodies for s, v in sensors_in.items()}
    wanted = _body_filter(body, reference)

    # 1. pairwise skeleton estimates (the later sensor of each pair is the source), checked
    order = [reference] + [n for n in names if n != reference]
    edges, corrs, reasons, errors = skeleton_pairs(bodies, order, method, wanted, progress)
    progress(1, 1, "pose graph")
    if not edges and len(names) == 2:
        raise errors[0]
    warnings += [f"pair left out of the pose graph: {e}" for e in errors]
    _log_skeleton_stage(method, edges, errors)
    reason_text = {n: "; ".join(dict.fromkeys(r)) for n, r in reasons.items() if r}
    sol = graph.solve(order, reference, edges, reason_text)
    warnings += [w for e in edges for w in e.warnings] + check_loops(sol.loop_closure)
    start_poses = dict(sol.sensor_to_ref)
    skeleton_sol = sol
    icp_results = {}
    clouds = {}
    floor_obs = []
    if method == "icp":  # the paper's: ICP on the clouds cropped around the person
        clouds = _load_clouds(sensors_in, corrs, progress)
        icp_results, final_edges, notes = paper_icp.refine_pairs(edges, sol.sensor_to_ref,
                                                                 clouds, corrs, progress)
        sol = graph.solve(order, reference, final_edges, reason_text)
        warnings += notes
        _log_refined("icp", icp_results)
    elif method == "planes":  # kinfuse's: floors, matched planar faces, people seen at once
        clouds = _load_clouds(sensors_in, corrs, progress)
        sol, icp_results, floor_obs, notes = _refine_planes(
            sensors_in, clouds, edges, corrs, sol, order, reference, reason_text, warnings,
            progress)
        warnings += notes
        _log_refined("planes", icp_results)

    apart = {}
    if sol is not skeleton_sol:  # the skeletons, then a depth refinement: do they agree?
        apart, notes = methods_apart(skeleton_sol, sol, method)
        warnings += notes

    # 2. world frame
    world_from_ref, world_doc, floor_info, floor_warnings = world_transform(
        sensors_in[reference], world)
    warnings += floor_warnings
    poses = {s: world_from_ref @ sol.sensor_to_ref[s] for s in order}
    _log.info("world %s%s", world_doc.get("frame"), f": floor from {floor_info['source']}, "
              f"{reference} {floor_info['height_of_reference_mm']:.0f} mm above it"
              if floor_info else "")

    # 3. diagnostics per sensor, from the pair that places it in the tree (its parent)
    rows = pair_rows(edges, icp_results, method, {f.sensor for f in floor_obs}, sol)
    diagnostics = sensor_diagnostics(order, reference, bodies, edges, rows, sol, warnings)
    for name, sig in sol.sigmas.items():
        _log.info("%s: stated RMS error %.2f deg / %.1f mm relative to %s", name,
                  sig["rot_deg"], sig["trans_mm"], reference)
    for name, a in apart.items():
        diagnostics[name].update(a)
    used = method
    result = CalibrationResult(
        Extrinsics(poses, world_doc, diagnostics), reference, used, rows,
        sol.loop_closure, floor_info, list(dict.fromkeys(warnings)), edges=sol.edge_errors,
        clouds={s: c for s, c in clouds.items()},
        start_poses={s: world_from_ref @ start_poses[s] for s in order},
        skeletons=_skeleton_samples(bodies, corrs, reference) if want_report else {},
    )
    return result


def _log_skeleton_stage(method: str, edges, errors) -> None:
    """-v: the skeleton stage's pairs (every method starts from them) and those left out."""
    _log.info("method %s; skeleton stage: %d pair(s)", method, len(edges))
    for e in edges:
        _log.info("skeleton %s->%s: %d instants, rms %.1f mm", e.src, e.dst, e.frames_used,
                  e.residual_rms_mm)
    for e in errors:
        _log.info("skeleton pair left out: %s", e)


def _log_refined(method: str, results: dict) -> None:
    """-v: what the depth refinement (icp or planes) did to each pair."""
    for (src, dst), r in results.items():
        _log.info("%s %s->%s: %s, fitness %.2f, rmse %.1f mm, moved %.2f deg / %.0f mm%s",
                  method, src, dst, "accepted" if r.accepted else "rejected", r.fitness,
                  r.inlier_rmse_mm, r.moved_deg, r.moved_mm,
                  f" ({r.reason or r.note})" if (r.reason or r.note) else "")


def _refine_planes(sensors_in, clouds, edges, corrs, sol, order, reference, reason_text,
                   warnings, progress):
    """--method planes: floors, matched vertical faces and people seen at once refine the
    skeleton poses, in two rounds (the second matches faces from the jointly solved poses).
    Returns (graph solution, results per pair, floor factors used, notes)."""
    bodies = {s: v.bodies for s, v in sensors_in.items()}
    floors = {n: floor_observation(n, c.full, _up_hint(sensors_in[n]))
              for n, c in clouds.items()}
    floor_obs = _consistent_floors(floors, sol.sensor_to_ref, reference, warnings)
    for n, c in clouds.items():  # the standing bodies without the floor under them
        f = floors[n]
        if f is not None and len(c.standing):
            c.standing = c.standing[c.standing @ f.normal + f.d_mm > 60.0]
    faces = {n: vertical_planes(c.full, floors[n].normal if floors[n] is not None
                                else _up_hint(sensors_in[n]), _people(bodies[n]), sensor=n)
             for n, c in clouds.items()}
    # two rounds: the second matches faces from the jointly solved poses
    cache: dict = {}
    for _round in range(ICP_ROUNDS):
        icp_edges, icp_results, notes = [], {}, []
        for k, e in enumerate(edges):
            progress(k, len(edges), f"ICP {e.src}->{e.dst}")
            res = _planes_pair(e, sol.sensor_to_ref, clouds, floors, faces,
                               corrs[(e.src, e.dst)], cache)
            icp_results[(e.src, e.dst)] = res
            if res.accepted:
                if res.note:  # one horizontal direction rests on the skeletons
                    notes.append(f"{e.src}->{e.dst}: {res.note}")
                icp_edges.append(_planes_edge(e, res))
            elif res.floor_aligned:
                notes.append(f"{e.src}->{e.dst}: planes kept the floor alignment only (yaw "
                             f"and position from the skeletons): {res.reason}")
            else:
                notes.append(f"{e.src}->{e.dst}: kept the skeleton result: {res.reason}")
        sol = graph.solve(order, reference, edges + icp_edges, reason_text, floor_obs)
    return sol, icp_results, floor_obs, notes


def _people(b, dwell: float = 0.25, radius_mm: float = 250.0) -> np.ndarray:
    """Where a sensor saw someone stand long enough to be in its static depth (pelvis
    positions with `dwell` of all body samples within `radius_mm`): bodies are not faces."""
    from scipy.spatial import cKDTree

    if b is None or not b.n_rows:
        return np.zeros((0, 3))
    pel = b.positions_mm[:, b.joint_set.pelvis_index][::3]
    counts = cKDTree(pel).query_ball_point(pel, radius_mm, return_length=True)
    return pel[counts >= dwell * len(pel)]


def _planes_pair(e: PairEstimate, poses, clouds, floors, faces, corr, cache: dict):
    """The plane refinement of one pair from the current poses, checked against the skeletons.
    `cache` keeps the pair's people (synchronised frames, static bodies) between rounds."""
    from kinfuse.calibrate.planes import Surfaces

    start = relative_pose(poses, e.src, e.dst)
    sc, dc = clouds[e.src], clouds[e.dst]
    if (e.src, e.dst) not in cache:
        ps, pd, _n_sync = synchronised_person(sc, dc)
        sp, dp = np.vstack([ps, sc.standing]), np.vstack([pd, dc.standing])
        cache[(e.src, e.dst)] = (np.vstack([sc.points, ps]), np.vstack([dc.points, pd]),
                                 Surfaces(sp, dp) if len(sp) and len(dp) else None)
    src_pts, dst_pts, surfaces = cache[(e.src, e.dst)]
    res = refine_planes(src_pts, dst_pts, start, floors[e.src], floors[e.dst],
                        src_planes=faces[e.src], dst_planes=faces[e.dst], surfaces=surfaces)
    res.frames = min(sc.frames, dc.frames)
    if res.accepted:
        ok, rs, ri = skeleton_consistent(res.T, start, corr, corr.joint_weights())
        if not ok:
            res.accepted, res.floor_aligned = False, False
            res.reason = (f"the plane fit contradicts the skeletons (median joint residual "
                          f"{ri:.0f} mm vs {rs:.0f} mm at the start)")
            res.T = start
    return res


def _planes_edge(e: PairEstimate, res) -> PairEstimate:
    """The pose-graph edge of an accepted plane fit (beside the pair's skeleton edge)."""
    n = max(res.src_points, 1)
    rmse = res.inlier_rmse_mm
    rot_sigma = float(np.degrees(rmse / 1000.0 / np.sqrt(n / 50)))
    trans_sigma = float(rmse / np.sqrt(n / 50))
    T = res.T_faces if res.T_faces is not None else res.T
    return PairEstimate(e.src, e.dst, T, "planes", frames_used=res.frames,
                        points_used=res.src_points, residual_rms_mm=rmse,
                        rot_sigma_deg=rot_sigma, trans_sigma_mm=trans_sigma, info=dict(e.info),
                        information=res.information,
                        stated_information=getattr(res, "faces_information", None))


def _consistent_floors(floors, start_poses, reference, warnings) -> list:
    """Floor factors for the pose graph: every sensor's floor that agrees with the reference's
    under the skeleton poses (a table top or a step taken for the floor would pull them)."""
    ref = floors.get(reference)
    ok = []
    for name, f in floors.items():
        if f is None:
            continue
        if ref is not None and name != reference:
            T = invert_transform(start_poses[reference]) @ start_poses[name]  # ref <- name
            n = T[:3, :3] @ f.normal
            tilt = np.degrees(np.arccos(np.clip(n @ ref.normal, -1, 1)))
            height = ref.normal @ (T[:3, :3] @ f.centroid_mm + T[:3, 3]) + ref.d_mm
            if tilt > FLOOR_TOLERANCE_DEG or abs(height) > MAX_FLOOR_HEIGHT_MM:
                warnings.append(f"sensor {name}: its floor plane is {tilt:.1f} deg / "
                                f"{height:.0f} mm off the reference's; not used")
                continue
        ok.append(f)
    return ok


def _chosen_ids(corrs, sensor: str) -> set[int]:
    ids = set()
    for (src, dst), c in corrs.items():
        for a, b, _n in c.track_pairs:
            if src == sensor:
                ids.add(a)
            if dst == sensor:
                ids.add(b)
    return ids


def _up_hint(s: SensorInput) -> np.ndarray:
    """Up in a sensor's frame: its IMU, else its people's spines, else the sensor's -y."""
    g = s.depth.gravity_down() if s.depth is not None else None
    if g is not None:
        return -np.asarray(g, dtype=float)
    b = s.bodies
    up = spine_up(b.positions_mm, b.confidence, b.joint_set) if b is not None and b.n_rows else None
    return up if up is not None else np.array([0.0, -1.0, 0.0])


def _strided_points(sub: np.ndarray, intr) -> np.ndarray:
    """Points of a depth image sampled every DEPTH_STRIDE-th row and column."""
    from kinfuse.camera import depth_to_points

    img = np.zeros((intr.height, intr.width), np.uint16)
    img[::DEPTH_STRIDE, ::DEPTH_STRIDE] = np.rint(sub).astype(np.uint16)
    return depth_to_points(img, intr, stride=DEPTH_STRIDE).astype(np.float32)


def _load_clouds(sensors_in, corrs, progress) -> dict[str, SensorCloud]:
    """Per sensor: the static scene (temporal median of its depth frames) as points, and the
    part of it within a radius of the reference person's path."""
    out = {}
    for k, (name, s) in enumerate(sensors_in.items()):
        progress(k, len(sensors_in), f"depth {name}")
        b = s.bodies
        ids = _chosen_ids(corrs, name)
        rows = np.isin(b.body_id, list(ids)) if ids else np.zeros(b.n_rows, bool)
        pel = b.positions_mm[rows][:, b.joint_set.pelvis_index]
        conf = b.confidence[rows][:, b.joint_set.pelvis_index]
        centres = pel[conf >= Confidence.LOW][::5]
        intr = s.depth.intrinsics()
        depths, last = [], None
        for t, depth in s.depth.frames():
            if last is None or t - last >= MIN_DEPTH_GAP_USEC:
                depths.append((t, depth))
                last = t
        if len(depths) > MAX_DEPTH_FRAMES:
            keep = np.linspace(0, len(depths) - 1, MAX_DEPTH_FRAMES).round().astype(int)
            depths = [depths[i] for i in keep]
        if not depths:
            raise CalibrationError(f"sensor {name}: no depth frames in {s.depth.path}; record "
                                   "with depth for ICP or use --method skeleton")
        static = static_depth([d for _, d in depths], stride=DEPTH_STRIDE)
        pts = _strided_points(static, intr)
        cloud = SensorCloud(name, crop_frame(pts, centres, CROP_RADIUS_MM), pts, len(depths))
        cloud.standing = crop_standing(pts, _people(b), _up_hint(s))
        # the reference person in each frame: the depth image and where their pelvis was
        t_rows, pel_all = b.t_usec[rows], pel
        order = np.argsort(t_rows, kind="stable")
        t_rows, pel_all = t_rows[order], pel_all[order]
        pt, pd, pp = [], [], []
        for t, depth in depths:
            i = np.searchsorted(t_rows, t)
            near = [k for k in (i - 1, i) if 0 <= k < len(t_rows) and abs(t_rows[k] - t) <= 40_000]
            if not near:
                continue
            pt.append(t)
            pd.append(np.asarray(depth)[::DEPTH_STRIDE, ::DEPTH_STRIDE].astype(np.uint16))
            pp.append(pel_all[near].mean(axis=0))
        cloud.person_t_usec = np.array(pt, dtype=np.int64)
        cloud.person_depth, cloud.person_pelvis_mm = pd, np.array(pp).reshape(-1, 3)
        cloud.static_depth = static
        cloud.to_points = functools.partial(_strided_points, intr=intr)
        out[name] = cloud
    return out


def _skeleton_samples(bodies, corrs, reference: str, n: int = 6) -> dict[str, np.ndarray]:
    """The reference person at a few common instants per sensor, in that sensor's frame (for
    the report: overlaid skeletons show the alignment)."""
    rows = {}
    for name, b in bodies.items():
        ids = list(_chosen_ids(corrs, name))
        r = np.nonzero(np.isin(b.body_id, ids))[0]
        rows[name] = r[np.argsort(b.t_usec[r], kind="stable")]
    ref_rows = rows.get(reference, np.zeros(0, int))
    if not len(ref_rows):
        return {}
    t_ref = bodies[reference].t_usec[ref_rows]
    times = t_ref[np.linspace(0, len(t_ref) - 1, min(n, len(t_ref))).round().astype(int)]
    out = {}
    for name, b in bodies.items():
        r = rows[name]
        if not len(r):
            continue
        t = b.t_usec[r]
        k = np.clip(np.searchsorted(t, times), 0, len(t) - 1)
        ok = np.abs(t[k] - times) <= 50_000
        if ok.any():
            out[name] = b.positions_mm[r[k[ok]]]
    return out
