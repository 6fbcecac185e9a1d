"""The world frame: z up, origin on the floor below the reference sensor, x along its view.

"Up" comes from the best evidence available, in this order: a floor plane found by RANSAC in the
reference sensor's depth (guided by the IMU or the people's spines so that a wall or a table top
is not taken for it), the IMU's gravity with the floor height from the people's feet, or, with
neither, the people's mean spine direction (approximate, and said so).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from kinfuse.errors import CalibrationError
from kinfuse.geometry import make_transform
from kinfuse.skeleton import Confidence

if TYPE_CHECKING:
    from kinfuse.calibrate.sources import SensorInput

RANSAC_HYPOTHESES = 400
RANSAC_INLIER_MM = 20.0
MAX_TILT_DEG = 35.0  # the floor normal must lie this close to the hinted up direction
FOOT_ABOVE_FLOOR_MM = 40.0
FLOOR_FRAMES = 3  # depth frames of the reference sensor searched for the floor
MIN_HEIGHT_MM = 200.0  # the floor is at least this far below the sensor  # foot joints sit about this high above the floor


@dataclass
class Floor:
    """A plane n . p + d = 0 in the reference frame, n pointing up (unit), d in mm."""

    normal: np.ndarray
    d_mm: float
    source: str  # depth | imu+feet | spine+feet
    inliers: int = 0
    rms_mm: float = float("nan")
    warnings: list[str] = field(default_factory=list)

    def height_mm(self, points: np.ndarray) -> np.ndarray:
        return points @ self.normal + self.d_mm


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def ransac_plane(points_mm: np.ndarray, up_hint: np.ndarray, rng=None,
                 hypotheses: int = RANSAC_HYPOTHESES, inlier_mm: float = RANSAC_INLIER_MM,
                 max_tilt_deg: float = MAX_TILT_DEG):
    """The plane with the most inliers among those within `max_tilt_deg` of `up_hint` that
    lie below the sensor (the origin) by at least MIN_HEIGHT_MM: a ceiling is level too.

    Vectorised: all hypotheses are scored at once on a subsample. Returns (normal, d, inlier
    mask) with the normal oriented along up_hint, or None when no horizontal plane is found.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    P = np.asarray(points_mm, dtype=float)
    if len(P) < 100:
        return None
    up = _unit(up_hint)
    sub = P[rng.choice(len(P), min(len(P), 20000), replace=False)]
    tri = sub[rng.integers(0, len(sub), (hypotheses, 3))]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-6
    n = n[ok] / norm[ok, None]
    n *= np.sign(n @ up)[:, None]
    tri = tri[ok]
    level = n @ up >= np.cos(np.radians(max_tilt_deg))
    if not level.any():
        return None
    n, tri = n[level], tri[level]
    d = -np.sum(n * tri[:, 0], axis=1)
    below = d >= MIN_HEIGHT_MM  # n . origin + d = d: the sensor's height above the plane
    if not below.any():
        return None
    n, tri, d = n[below], tri[below], d[below]
    counts = (np.abs(sub @ n.T + d) < inlier_mm).sum(axis=0)
    best = int(np.argmax(counts))
    normal, dd = n[best], d[best]
    # Refine on every inlier of the full cloud by a least-squares plane.
    for _ in range(2):
        inl = np.abs(P @ normal + dd) < inlier_mm
        Q = P[inl]
        c = Q.mean(axis=0)
        _, _, Vt = np.linalg.svd(Q - c, full_matrices=False)
        normal = Vt[2] * np.sign(Vt[2] @ up)
        dd = -normal @ c
    inl = np.abs(P @ normal + dd) < inlier_mm
    return normal, float(dd), inl


def spine_up(positions_mm: np.ndarray, confidence: np.ndarray, js) -> np.ndarray | None:
    """Mean pelvis -> neck direction of confident bodies: people stand roughly upright."""
    pel, neck = js.pelvis_index, js.torso_indices[3]
    ok = (confidence[:, pel] >= 2) & (confidence[:, neck] >= 2)
    if ok.sum() < 10:
        return None
    v = positions_mm[ok, neck] - positions_mm[ok, pel]
    return _unit((v / np.linalg.norm(v, axis=1, keepdims=True)).mean(axis=0))


def feet_floor(up: np.ndarray, feet_mm: np.ndarray) -> float | None:
    """d of the plane with normal `up` that lies under the people's feet."""
    if len(feet_mm) < 10:
        return None
    h = feet_mm @ up
    return float(-(np.percentile(h, 10) - FOOT_ABOVE_FLOOR_MM))


def find_floor(points_mm: np.ndarray | None, gravity_up: np.ndarray | None,
               spine: np.ndarray | None, feet_mm: np.ndarray | None) -> Floor:
    """The floor in the reference frame from depth, IMU and skeleton evidence (any may be None)."""
    warnings = []
    hint = gravity_up if gravity_up is not None else spine
    if hint is None:
        hint = np.array([0.0, -1.0, 0.0])  # the sensor's up when mounted level
        warnings.append("no IMU gravity or standing person to tell up; assumed the reference "
                        "sensor is mounted level")
    if points_mm is not None and len(points_mm) >= 100:
        found = ransac_plane(points_mm, hint)
        if found is not None:
            normal, d, inl = found
            rms = float(np.sqrt(np.mean((points_mm[inl] @ normal + d) ** 2)))
            floor = Floor(normal, d, "depth", int(inl.sum()), rms, warnings)
            if feet_mm is not None and len(feet_mm) >= 10:
                h = np.median(floor.height_mm(feet_mm))
                if not -150 <= h <= 300:
                    floor.warnings.append(
                        f"the people's feet are {h:.0f} mm from the plane found in depth; it may "
                        "be a table or a step, not the floor")
            return floor
        warnings.append("no floor plane in the reference sensor's depth (does it see the floor?)")
    if hint is None or feet_mm is None or len(feet_mm) < 10:
        raise CalibrationError(
            "cannot place the floor: no depth of the floor and no feet seen; record depth with the "
            "floor in view, or use --world sensor")
    d = feet_floor(_unit(hint), feet_mm)
    source = "imu+feet" if gravity_up is not None else "spine+feet"
    if gravity_up is None:
        warnings.append("floor from the people's spines and feet only (about 1-2 degrees); record "
                        "depth of the floor or IMU for a better world frame")
    return Floor(_unit(hint), d, source, 0, float("nan"), warnings)


def world_from_reference(floor: Floor) -> np.ndarray:
    """world <- reference: z up, origin on the floor under the sensor, x its view on the floor."""
    z = floor.normal
    origin = -floor.d_mm * z  # the sensor centre (0, 0, 0) dropped onto the plane
    view = np.array([0.0, 0.0, 1.0])
    x = view - (view @ z) * z
    if np.linalg.norm(x) < 1e-3:
        raise CalibrationError("the reference sensor looks straight down: its view direction "
                               "gives no x axis on the floor; pick another --reference")
    x = _unit(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: world axes in the reference frame
    return make_transform(R, -R @ origin)


def world_transform(ref: SensorInput, world: str):
    """(world <- reference, world description, floor info, warnings) for --world."""
    if world == "sensor":
        return np.eye(4), {"frame": "sensor", "reference": ref.sensor, "units": "mm"}, None, []
    floor = _floor(ref)
    info = {"source": floor.source, "inliers": floor.inliers, "rms_mm": floor.rms_mm,
            "height_of_reference_mm": float(floor.d_mm)}
    doc = {"frame": "floor", "reference": ref.sensor, "units": "mm", "up": "+z",
           "origin": "floor below the reference sensor",
           "x": "reference view direction on the floor", "floor": floor.source}
    return world_from_reference(floor), doc, info, list(floor.warnings)


def _floor(ref: SensorInput):
    """The floor in the reference sensor's frame from its depth, IMU and skeletons."""
    from kinfuse.camera import depth_to_points

    b = ref.bodies
    feet, spine = None, None
    if b is not None and b.n_rows:
        js = b.joint_set
        feet_idx = [i for i, n in enumerate(js.joint_names) if n.upper().startswith("FOOT")]
        conf_ok = b.confidence[:, feet_idx] >= Confidence.MEDIUM
        feet = b.positions_mm[:, feet_idx][conf_ok]
        spine = spine_up(b.positions_mm, b.confidence, js)
    gravity_up = None
    points = None
    if ref.depth is not None:
        g = ref.depth.gravity_down()
        if g is not None:
            gravity_up = -np.asarray(g, dtype=float)
        intr = ref.depth.intrinsics()
        chunks = []
        for _, depth in ref.depth.frames():
            chunks.append(depth_to_points(depth, intr, stride=4))
            if len(chunks) >= FLOOR_FRAMES:
                break
        if chunks:
            points = np.concatenate(chunks)
    floor = find_floor(points, gravity_up, spine, feet)
    if gravity_up is not None and spine is not None and float(gravity_up @ spine) < 0.5:
        floor.warnings.append(
            f"sensor {ref.sensor}: the IMU's up and the people's spines disagree by "
            f"{np.degrees(np.arccos(np.clip(gravity_up @ spine, -1, 1))):.0f} deg")
    return floor
