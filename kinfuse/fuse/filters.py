"""Which bodies are fit to fuse: not too close to or too far from their sensor, inside the
tracking area on the floor, with enough confident joints. Also reads the area file.

area.json: {"kinfuse": "area", "version": 1, "polygon_mm": [[x, y], ...]}, a polygon on the
floor in world x, y (the calibrated world has z up); a bare list of [x, y] points also works.
At most MAX_AREA_POINTS corners, each within WORLD_POSITION_LIMIT_MM (docs/robustness.md).
"""

from __future__ import annotations

import numpy as np

from kinfuse.errors import FormatError
from kinfuse.io.base import read_json
from kinfuse.io.values import WORLD_POSITION_LIMIT_MM

# A floor outline drawn by hand or traced from a plan has tens of corners; every body is tested
# against every edge, so the count is also the filter's cost per body.
MAX_AREA_POINTS = 10_000


def read_area(path) -> np.ndarray:
    """The tracking-area polygon (K, 2) in world mm from an area JSON file."""
    path = str(path)
    doc = read_json(path, what="tracking area")
    points = doc.get("polygon_mm") if isinstance(doc, dict) else doc
    return as_polygon(points, path)


def as_polygon(points, path="<area>") -> np.ndarray:
    if isinstance(points, (list, tuple)) and len(points) > MAX_AREA_POINTS:
        raise FormatError(path, "polygon_mm", f"{len(points)} points: more than "
                          f"{MAX_AREA_POINTS} (docs/robustness.md)")
    try:
        poly = np.array(points, dtype=float)
    except (TypeError, ValueError, OverflowError):
        poly = np.zeros((0,))
    if poly.ndim != 2 or poly.shape[1] != 2 or len(poly) < 3 or not np.isfinite(poly).all():
        raise FormatError(path, "polygon_mm", "expected at least 3 [x, y] points in mm")
    if len(poly) > MAX_AREA_POINTS:
        raise FormatError(path, "polygon_mm", f"{len(poly)} points: more than "
                          f"{MAX_AREA_POINTS} (docs/robustness.md)")
    if not np.abs(poly).max() <= WORLD_POSITION_LIMIT_MM:  # beyond, the edge tests overflow
        raise FormatError(path, "polygon_mm", f"a corner is {np.abs(poly).max():g} mm out, beyond "
                          f"{WORLD_POSITION_LIMIT_MM:g} mm (1000 km): not a floor in mm")
    return poly


def inside_polygon(xy: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Even-odd rule for points (N, 2) against a polygon (K, 2), vectorised over both."""
    a = polygon
    b = np.roll(polygon, -1, axis=0)
    x, y = xy[:, 0:1], xy[:, 1:2]
    crosses = (a[:, 1] > y) != (b[:, 1] > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = a[:, 0] + (y - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
    return np.count_nonzero(crosses & (x < x_at), axis=1) % 2 == 1


def filter_codes(pelvis, conf, min_d2, max_d2, min_joints) -> np.ndarray | None:
    """Why each body (pelvis (N, 3) in its sensor's frame, confidences (N, J)) is dropped, its
    first reason: 1 too near, 2 too far, 4 fewer than min_joints confident joints; 0 kept
    (3, outside the area, is the caller's). None when every body is kept (the common case,
    decided in a few array operations)."""
    if not len(pelvis):
        return None
    d2 = np.square(pelvis) @ _ONES3  # (few calls: each costs about a microsecond)
    if min_joints <= 0:
        weak = np.zeros(len(pelvis), bool)
    elif min_joints == 1:
        weak = ~np.logical_or.reduce(conf, 1)  # what .any(1) runs
    else:
        weak = np.count_nonzero(conf, axis=1) < min_joints
    # one count, not three reductions (each costs more than the comparisons)
    dropped = d2 < min_d2
    dropped |= d2 > max_d2
    dropped |= weak
    if not np.count_nonzero(dropped):
        return None
    return np.where(d2 < min_d2, 1, np.where(d2 > max_d2, 2, np.where(weak, 4, 0)))


_ONES3 = np.ones(3)


class BodyFilter:
    """Thresholds; `keep` returns a mask over one instant's bodies (all sensors) and counts what
    it dropped per sensor in `dropped[reason]` (arrays indexed by sensor)."""

    REASONS = ("near", "far", "area", "weak")  # codes 1..4, a body counted under its first

    def __init__(self, pelvis: int, n_sensors: int, min_distance_mm: float = 500.0,
                 max_range_mm: float | None = 6000.0, area: np.ndarray | None = None,
                 min_confident_joints: int = 1):
        self.pelvis = pelvis
        self.n_sensors = n_sensors
        self.min_d2 = float(min_distance_mm) ** 2
        self.max_d2 = float(max_range_mm) ** 2 if max_range_mm else np.inf
        self.area = area
        self.min_confident_joints = min_confident_joints
        self.dropped = {r: np.zeros(n_sensors, np.int64) for r in self.REASONS}

    def keep(self, sensor: np.ndarray, pos_sensor_mm: np.ndarray, pos_world_mm: np.ndarray,
             confidence: np.ndarray, pelvis_sensor_mm: np.ndarray | None = None) -> np.ndarray:
        """sensor (N,); pos_*: (N, J, 3) in each body's sensor frame and the world; (N, J).
        The pelvis in the sensor frame (N, 3) may be given instead of pos_sensor_mm. Returns
        the mask of bodies kept, or None when all are."""
        p = pos_sensor_mm[:, self.pelvis] if pelvis_sensor_mm is None else pelvis_sensor_mm
        codes = filter_codes(p, confidence, self.min_d2, self.max_d2,
                             max(self.min_confident_joints, 0))
        if codes is None:
            if self.area is None:
                return None  # keep all
            codes = np.zeros(len(p), np.int64)
        if self.area is not None:
            out = ~inside_polygon(pos_world_mm[:, self.pelvis, :2], self.area)
            # outside the area ranks after too near / too far, before too weak
            codes[out & ((codes == 0) | (codes == 4))] = 3
        if not codes.any():
            return None  # keep all
        for code, reason in enumerate(self.REASONS, start=1):
            self.dropped[reason] += np.bincount(sensor[codes == code], minlength=self.n_sensors)
        return codes == 0

    def counts(self, k: int) -> dict:
        return {r: int(v[k]) for r, v in self.dropped.items()}
