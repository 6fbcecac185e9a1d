"""`--method checkerboard`: OpenCV corners on each sensor's IR image, solvePnP with the depth
camera's intrinsics (IR and depth share the camera), board poses paired by time.

Hold the board upright: a board with an even number of inner corners along one side looks the
same turned by 180 degrees, so the corner order is made to start at the corner highest in the
image, which is the same physical corner for upright sensors seeing the board's front.
"""

from __future__ import annotations

import numpy as np

from kinfuse.calibrate import graph
from kinfuse.calibrate.estimate import PairEstimate
from kinfuse.calibrate.result import CalibrationResult
from kinfuse.calibrate.selfcheck import (
    REFUSE_DEG,
    REFUSE_MM,
    WARN_DEG,
    WARN_MM,
    check_loops,
)
from kinfuse.calibrate.sources import sensor_inputs
from kinfuse.calibrate.world import world_transform
from kinfuse.errors import CalibrationError, UsageError
from kinfuse.geometry import (
    invert_transform,
    make_transform,
    rotation_chordal_mean,
    transform_error,
)
from kinfuse.io.extrinsics import Extrinsics

SYNC_TOLERANCE_USEC = 20_000
MIN_BOARD_FRAMES = 3
MAX_FRAMES = 300  # IR frames looked at per sensor (spread over the recording)


def ir_to_8bit(ir: np.ndarray) -> np.ndarray:
    """A uint16 IR image scaled for corner detection (robust to the few very bright pixels)."""
    v = ir.astype(np.float32)
    lo, hi = np.percentile(v, [1, 99])
    return np.clip((v - lo) * (255.0 / max(hi - lo, 1.0)), 0, 255).astype(np.uint8)


def board_points(board: tuple[int, int], square_mm: float) -> np.ndarray:
    """Inner-corner coordinates (cols*rows, 3) on the board plane (z = 0), mm."""
    cols, rows = board
    g = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2).astype(np.float64)
    return np.hstack([g * square_mm, np.zeros((len(g), 1))])


def detect_board(image8: np.ndarray, board, intrinsics, square_mm: float):
    """camera <- board 4x4 (mm) and the reprojection RMS (px), or None when not found."""
    import cv2

    found, corners = cv2.findChessboardCorners(
        image8, tuple(board), flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not found:
        return None
    corners = cv2.cornerSubPix(image8, corners, (5, 5), (-1, -1),
                               (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 0.01))
    corners = corners.reshape(-1, 2)
    if corners[0, 1] > corners[-1, 1]:  # canonical order: start at the top of the image
        corners = corners[::-1].copy()
    K, dist = intrinsics.to_opencv()
    obj = board_points(board, square_mm)
    ok, rvec, tvec = cv2.solvePnP(obj, corners, K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        return None
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - corners) ** 2, axis=1))))
    R, _ = cv2.Rodrigues(rvec)
    return make_transform(R, tvec.reshape(3)), rms


def board_poses(source, board, square_mm, progress=None) -> tuple[np.ndarray, list, list]:
    """(times, camera <- board poses, reprojection RMS) for every IR frame showing the board."""
    intr = source.intrinsics()
    frames = list(source.ir_frames())
    if not frames:
        raise CalibrationError(f"sensor {source.sensor}: no IR frames in {source.path}; record "
                               "with IR (k4arecorder records it with depth) for --method checkerboard")
    if len(frames) > MAX_FRAMES:
        keep = np.linspace(0, len(frames) - 1, MAX_FRAMES).round().astype(int)
        frames = [frames[i] for i in keep]
    times, poses, rms = [], [], []
    for t, ir in frames:
        found = detect_board(ir_to_8bit(ir), board, intr, square_mm)
        if found is not None:
            times.append(t)
            poses.append(found[0])
            rms.append(found[1])
    return np.array(times, dtype=np.int64), poses, rms


def estimate_pair(src: str, dst: str, seen: dict, tolerance_usec: int = SYNC_TOLERANCE_USEC,
                  ) -> PairEstimate:
    """dst <- src from the board poses of both sensors at common instants."""
    ts, Ps, _ = seen[src]
    td, Pd, _ = seen[dst]
    Ts = []
    for i, t in enumerate(ts):
        if len(td) == 0:
            break
        j = int(np.argmin(np.abs(td - t)))
        if abs(int(td[j]) - int(t)) <= tolerance_usec:
            Ts.append(Pd[j] @ invert_transform(Ps[i]))  # dst <- board <- src
    if len(Ts) < MIN_BOARD_FRAMES:
        raise CalibrationError(
            f"sensors {src} and {dst}: the board was seen by both at once in {len(Ts)} frames "
            f"(need {MIN_BOARD_FRAMES}); hold it still where both sensors see its front")
    Ts = np.array(Ts)
    T = _mean_pose(Ts)
    spread = np.linalg.norm(Ts[:, :3, 3] - T[:3, 3], axis=1)
    est = PairEstimate(src, dst, T, "checkerboard", frames_used=len(Ts),
                       points_used=len(Ts) * 0, residual_rms_mm=float(np.sqrt(np.mean(spread**2))),
                       rot_sigma_deg=0.2 / np.sqrt(len(Ts)), trans_sigma_mm=5 / np.sqrt(len(Ts)))
    # self-check: the board poses of the first and the second half of the frames must give one
    # transform (a board seen at 1-2 m fixes a pair to ~1 mm and 0.1 deg; a sensor bumped, a
    # board flipped 180 deg between views or corners found on the wrong board do not)
    half = len(Ts) // 2
    if half >= 2:
        rot, trans = transform_error(_mean_pose(Ts[:half]), _mean_pose(Ts[half:]))
        est.info.update(halves_rot_deg=round(rot, 3), halves_trans_mm=round(trans, 1))
        what = (f"sensors {src} and {dst}: the board's first and second half of the frames give "
                f"poses {rot:.2f} deg / {trans:.0f} mm apart")
        if rot > REFUSE_DEG or trans > REFUSE_MM:
            raise CalibrationError(f"{what} (refused above {REFUSE_DEG:.0f} deg / "
                                   f"{REFUSE_MM:.0f} mm): did a sensor move, or the board flip? "
                                   "Hold one board still where both sensors see its front")
        if rot > WARN_DEG or trans > WARN_MM:
            est.warnings.append(f"{what}: check the result before use")
    return est


def _mean_pose(Ts: np.ndarray) -> np.ndarray:
    """Chordal mean rotation and median translation of per-frame transforms (K, 4, 4)."""
    return make_transform(rotation_chordal_mean(Ts[:, :3, :3]), np.median(Ts[:, :3, 3], axis=0))


def calibrate_checkerboard(inputs, reference, board, square_mm, world, progress):

    if square_mm is None or square_mm <= 0:
        raise UsageError("--method checkerboard needs the board's square size (--square-mm)")
    if len(board) != 2 or min(board) < 2:
        raise UsageError(f"board must be inner corners COLSxROWS (both >= 2), got {board}")
    sensors_in = sensor_inputs(inputs, progress)
    names = list(sensors_in)
    if len(names) < 2:
        raise CalibrationError("checkerboard calibration needs the recordings of two or more sensors")
    reference = reference or names[0]
    if reference not in sensors_in:
        raise UsageError(f"reference sensor {reference!r} is not among the inputs")
    seen = {}
    for k, (name, s) in enumerate(sensors_in.items()):
        progress(k, len(names), f"board in {name}")
        if s.depth is None or not hasattr(s.depth, "ir_frames"):
            raise CalibrationError(f"sensor {name}: no recording with IR images; give its MKV")
        seen[name] = board_poses(s.depth, board, square_mm)
        if len(seen[name][0]) == 0:
            raise CalibrationError(
                f"sensor {name}: no {board[0]}x{board[1]} checkerboard found in its IR images; "
                "check --board (inner corners), light the board evenly and keep it within 2 m")
    order = [reference] + [n for n in names if n != reference]
    edges, reasons = [], {}
    for i, dst in enumerate(order):
        for src in order[i + 1:]:
            try:
                edges.append(estimate_pair(src, dst, seen))
            except CalibrationError as e:
                reasons.setdefault(src, str(e))
                reasons.setdefault(dst, str(e))
    if not edges and len(names) == 2:
        raise CalibrationError(next(iter(reasons.values())))
    sol = graph.solve(order, reference, edges, reasons)
    warnings_pairs = [w for e in edges for w in e.warnings] + check_loops(sol.loop_closure)
    diagnostics = {reference: {"method": "reference"}}
    parent = {c: p for p, c in sol.tree_edges}
    for s in order[1:]:
        e = next(x for x in edges if {x.src, x.dst} == {s, parent[s]})
        diagnostics[s] = {"method": "checkerboard", "relative_to": parent[s],
                          "frames_used": e.frames_used,
                          "residual_rms_mm": round(e.residual_rms_mm, 2),
                          "reprojection_rms_px": round(float(np.mean(seen[s][2])), 3),
                          "warnings": [w for w in warnings_pairs if s in w]}
    world_from_ref, world_doc, floor_info, warnings = world_transform(sensors_in[reference], world)
    poses = {s: world_from_ref @ sol.sensor_to_ref[s] for s in order}
    return CalibrationResult(Extrinsics(poses, world_doc, diagnostics), reference, "checkerboard",
                             loop_closure=sol.loop_closure, floor=floor_info,
                             warnings=warnings_pairs + warnings)
