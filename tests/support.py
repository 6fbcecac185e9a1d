"""Helpers that only tests and benchmarks use (kept out of the package: issue 12)."""

from __future__ import annotations

import numpy as np

from kinfuse.calibrate.sources import DepthSource
from kinfuse.geometry import invert_transform


def relative_to_reference(result, sensor: str) -> np.ndarray:
    """reference <- sensor of a CalibrationResult (to compare against ground truth)."""
    ext = result.extrinsics
    return invert_transform(ext.pose(result.reference)) @ ext.pose(sensor)


class ArrayDepthSource(DepthSource):
    """In-memory depth (simulator captures) for calibrate's tests and benchmarks."""

    def __init__(self, sensor: str, frames: list, intrinsics, gravity_down=None,
                 path: str = "<memory>", ir: list | None = None):
        self.sensor, self.path = sensor, path
        self._frames, self._intr, self._g, self._ir = frames, intrinsics, gravity_down, ir or []

    def ir_frames(self):
        yield from self._ir

    def intrinsics(self):
        return self._intr

    def frames(self):
        yield from self._frames

    def gravity_down(self):
        return None if self._g is None else np.asarray(self._g, dtype=float)


def truth_in_sensor(sim, sensor: str, frame: int) -> tuple[np.ndarray, np.ndarray]:
    """(person ids (P,), true joints (P, J, 3)) of a Simulation's master frame `frame` in
    `sensor`'s frame."""
    T = np.linalg.inv(sim.extrinsics.pose(sensor))
    t = sim.truth[frame]
    return t.person_ids, t.positions_mm @ T[:3, :3].T + T[:3, 3]


def write_body_streams(sim, folder) -> list:
    """Each sensor's body stream of a Simulation as `<sensor>.bodies.jsonl` in folder (paths in
    the simulation's sensor order)."""
    from pathlib import Path

    from kinfuse.io.bodies_jsonl import BodiesJsonlWriter

    paths = []
    for s in sim.sensor_ids:
        paths.append(Path(folder) / f"{s}.bodies.jsonl")
        with BodiesJsonlWriter(paths[-1], s) as w:
            for f in sim.bodies(s):
                w.write(f)
    return paths
