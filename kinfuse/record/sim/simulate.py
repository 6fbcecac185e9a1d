"""`simulate(...)`: a whole simulated session in memory, for tests and benchmarks."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from kinfuse.io.extrinsics import Extrinsics
from kinfuse.io.truth import TruthFrame
from kinfuse.record.backend import Capture, SensorSpec
from kinfuse.record.sim.backend import SimBackend
from kinfuse.skeleton import BodyFrame


@dataclass
class Simulation:
    """Everything a simulated session holds: captures in time order, truth per master frame."""

    sensors: list[SensorSpec]
    captures: list[Capture]
    truth: list[TruthFrame]
    extrinsics: Extrinsics  # the true sensor_to_world, world = floor frame, z up, mm
    info: dict
    backend: SimBackend

    @property
    def sensor_ids(self) -> list[str]:
        return [s.id for s in self.sensors]

    def bodies(self, sensor: str) -> list[BodyFrame]:
        """The body stream of one sensor (sensor frame, mm), one BodyFrame per 30 Hz frame."""
        return [c.bodies for c in self.captures if c.sensor == sensor and c.bodies is not None]

    def depth_captures(self, sensor: str) -> list[Capture]:
        """The captures of one sensor that carry a depth image."""
        return [c for c in self.captures if c.sensor == sensor and c.depth is not None]


def simulate(scene: str = "paper", seed: int = 0, *, progress: Callable | None = None,
             **options) -> Simulation:
    """Run SimBackend(scene, seed, **options) to the end and keep everything in memory.

    options are SimBackend's: sensors, people, seconds, depth, depth_fps, ir, tracking,
    depth_model, room. `progress(done, total)` is called once per master frame.
    """
    backend = SimBackend(scene, seed, **options)
    captures: list[Capture] = []
    truth: list[TruthFrame] = []
    for k, (caps, frame) in enumerate(backend.frames()):
        captures.extend(caps)
        truth.append(frame)
        if progress is not None:
            progress(k + 1, backend.n_frames)
    return Simulation(list(backend.sensors), captures, truth, backend.extrinsics(),
                      backend.session_info(), backend)
