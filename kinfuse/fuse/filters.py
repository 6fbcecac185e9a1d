"""Which bodies are fit to fuse: not too close to or too far from their sensor, inside the
tracking area on the floor, with enough confident joints. Also reads the area file.

area.json: {"kinfuse": "area", "version": 1, "polygon_mm": [[x, y], ...]}, a polygon on the
floor in world x, y (the calibrated world has z up); a bare list of [x, y] points also works.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import orjson

from kinfuse.errors import FormatError
from kinfuse.skeleton import Confidence


def read_area(path) -> np.ndarray:
    """The tracking-area polygon (K, 2) in world mm from an area JSON file."""
    path = str(path)
    try:
        with open(path, "rb") as f:
            doc = orjson.loads(f.read())
    except FileNotFoundError:
        raise FormatError(path, None, "file not found") from None
    except orjson.JSONDecodeError as e:
        raise FormatError(path, f"byte {e.pos}", f"not valid JSON ({e.msg})") from None
    points = doc.get("polygon_mm") if isinstance(doc, dict) else doc
    return as_polygon(points, path)


def as_polygon(points, path="<area>") -> np.ndarray:
    try:
        poly = np.array(points, dtype=float)
    except (TypeError, ValueError):
        poly = np.zeros((0,))
    if poly.ndim != 2 or poly.shape[1] != 2 or len(poly) < 3 or not np.isfinite(poly).all():
        raise FormatError(path, "polygon_mm", "expected at least 3 [x, y] points in mm")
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


@dataclass
class BodyFilter:
    """Thresholds; `keep` returns a mask over a frame's bodies and counts what it dropped."""

    pelvis: int
    min_distance_mm: float = 500.0
    max_range_mm: float | None = 6000.0
    area: np.ndarray | None = None
    min_confident_joints: int = 5

    def __post_init__(self):
        self.dropped = {"near": 0, "far": 0, "area": 0, "weak": 0}

    def keep(self, pos_sensor_mm: np.ndarray, pos_world_mm: np.ndarray,
             confidence: np.ndarray) -> np.ndarray:
        """pos_*: (N, J, 3) in the sensor's and the world frame; confidence (N, J)."""
        rng = np.linalg.norm(pos_sensor_mm[:, self.pelvis], axis=1)
        near = rng < self.min_distance_mm
        far = rng > self.max_range_mm if self.max_range_mm else np.zeros_like(near)
        weak = np.count_nonzero(confidence >= Confidence.MEDIUM, axis=1) < self.min_confident_joints
        bad = near | far | weak
        if self.area is not None:
            out = ~inside_polygon(pos_world_mm[:, self.pelvis, :2], self.area)
            self.dropped["area"] += int(np.count_nonzero(out & ~bad))
            bad |= out
        self.dropped["near"] += int(near.sum())
        self.dropped["far"] += int((far & ~near).sum())
        self.dropped["weak"] += int((weak & ~near & ~far).sum())
        return ~bad
