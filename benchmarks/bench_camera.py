"""Depth image -> point cloud: time per 640x576 NFOV frame (target well under 50 ms)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from kinfuse.camera import CameraCalibration, depth_to_points

DATA = Path(__file__).parent.parent / "tests" / "data"


def _median_ms(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1000.0)


def run(quick: bool = False) -> list[dict]:
    calib = CameraCalibration.from_file(DATA / "calibration.json")
    intr = calib.depth
    t0 = time.perf_counter()
    intr.ray_table()  # built once per camera, then cached
    table_ms = (time.perf_counter() - t0) * 1000.0
    # A frame shaped like a real one: a smooth surface with ~25% invalid (zero) pixels.
    rng = np.random.default_rng(0)
    depth = rng.integers(500, 4000, size=(intr.height, intr.width)).astype(np.uint16)
    depth[rng.random(depth.shape) < 0.25] = 0
    repeats = 10 if quick else 50
    per_frame = _median_ms(lambda: depth_to_points(depth, intr), repeats)
    strided = _median_ms(lambda: depth_to_points(depth, intr, stride=4), repeats)
    pts = rng.uniform([-1500, -1500, 500], [1500, 1500, 4000], size=(100_000, 3))
    project = _median_ms(lambda: intr.project(pts), repeats)
    return [
        {"name": "depth_to_points 640x576 frame", "value": round(per_frame, 2), "unit": "ms",
         "target": "< 50", "ok": per_frame < 50},
        {"name": "depth_to_points stride 4", "value": round(strided, 2), "unit": "ms"},
        {"name": "ray table build (once per camera)", "value": round(table_ms, 1), "unit": "ms",
         "note": "ray_table() undistorts every pixel once (20 Gauss-Newton passes, vectorised) "
                 "and is cached on the Intrinsics"},
        {"name": "project 100k points", "value": round(project, 2), "unit": "ms"},
    ]
