"""Named scenes: a room, where the sensors hang, who walks where, for how long.

- paper:  the source paper's set-up: 2 sensors ~90 degrees apart, one person who walks around
          for 40 % of the time, then stands beside three calibration boxes placed in line
          2.5-3 m from both sensors, facing them (standing after ~65 % of the time).
- crowd:  3 sensors around a 6 x 6 m room, 8 people wandering with pauses.
- facing: 2 sensors facing each other 5 m apart, 3 people walking between them.
- room4:  4 sensors in the corners of a 5 x 5 m room, 1 person walking in the middle
          (multi-sensor calibration).
- walk:   2 sensors ~90 degrees apart, 1 person walking 36 s (skeleton-based calibration).
`sensors`, `people` and `seconds` override a scene's defaults: a count (the scene places them)
or explicit sensor poses (4x4 sensor_to_world) / PersonSpecs; `room` replaces the room.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from kinfuse.errors import UsageError
from kinfuse.record.sim.rig import wall_mounts
from kinfuse.record.sim.scene import Box, Room
from kinfuse.record.sim.walkers import PersonSpec, Waypoint


@dataclass
class SceneSetup:
    name: str
    room: Room
    sensor_poses: list[np.ndarray]  # sensor_to_world, mm
    people: list[PersonSpec]
    seconds: float


@dataclass(frozen=True)
class _Scene:
    room: Room
    center_xy: tuple[float, float]
    angles: Callable[[int], np.ndarray]  # n sensors -> wall angles (degrees) seen from centre
    n_sensors: int
    n_people: int
    seconds: float
    people: Callable[[Room, int, float, np.random.Generator, list[np.ndarray]], list[PersonSpec]]
    aim_xy: tuple[float, float] | None = None  # where the sensors look (default: the centre)
    aim_z_mm: float = 900.0


def _wanderers(room, n, seconds, rng, region=None, avoid=()) -> list[PersonSpec]:
    """n people starting at free points at least 800 mm apart, wandering for good."""
    starts: list[np.ndarray] = list(avoid)
    people = []
    for _ in range(n):
        for _ in range(200):
            p = room.random_free_point(rng, 600.0, region)
            if all(np.linalg.norm(p - q) > 800.0 for q in starts):
                break
        starts.append(p)
        people.append(PersonSpec(start_xy=(float(p[0]), float(p[1])), wander_region=region,
                                 speed_mm_s=float(rng.uniform(1000.0, 1400.0)),
                                 start_heading_deg=float(rng.uniform(-180, 180))))
    return people


# -- paper -----------------------------------------------------------------------------------------

# The sensors hang on two walls looking at _PAPER_C (2450 mm away), 90 degrees apart; the
# boxes stand on the bisector beyond it, 2.5-3 m from both; the person stands on the near side.
_PAPER_C = np.array([2700.0, 2700.0])
_DIAG = np.array([1.0, 1.0]) / np.sqrt(2.0)  # the bisector between the two default sensors
_PAPER_STAND = _PAPER_C - 550.0 * _DIAG
_PAPER_BOXES = tuple(
    Box(tuple(_PAPER_C + s * _DIAG), (280.0, 280.0, h), 45.0, f"calibration box {i}")
    for i, (s, h) in enumerate([(100.0, 500.0), (390.0, 800.0), (680.0, 650.0)])
)


def _paper_people(room, n, seconds, rng, poses):
    stand = _PAPER_STAND  # at the near end of the box line, clear of both views
    mid = np.mean([T[:2, 3] for T in poses[:2]], axis=0)
    region = (1200.0, 1200.0, 4800.0, 4800.0)
    p = room.random_free_point(rng, 600.0, region)
    ref = PersonSpec(start_xy=(float(p[0]), float(p[1])), wander_s=0.4 * seconds,
                     route=(Waypoint(float(stand[0]), float(stand[1]), float("inf"),
                                     (float(mid[0]), float(mid[1]))),),
                     wander_region=region)
    return [ref] + _wanderers(room, n - 1, seconds, rng, region, avoid=[p, stand])


def _facing_people(room, n, seconds, rng, poses):
    return _wanderers(room, n, seconds, rng, region=(1300.0, 800.0, 4300.0, 4200.0))


def _central_people(room, n, seconds, rng, poses):
    return _wanderers(room, n, seconds, rng, region=(1500.0, 1500.0, 4500.0, 4500.0))


def _room4_people(room, n, seconds, rng, poses):
    return _wanderers(room, n, seconds, rng, region=(1200.0, 1200.0, 3800.0, 3800.0))


def _room_people(room, n, seconds, rng, poses):
    return _wanderers(room, n, seconds, rng)


SCENES: dict[str, _Scene] = {
    "paper": _Scene(Room(6000.0, 6000.0, 2700.0, _PAPER_BOXES), tuple(_PAPER_C),
                    lambda n: np.linspace(180.0, 270.0, n) if n > 1 else np.array([225.0]),
                    2, 1, 20.0, _paper_people, None, 600.0),
    "crowd": _Scene(Room(6000.0, 6000.0, 2700.0, (
        Box((4400.0, 1700.0), (1200.0, 700.0, 750.0), 10.0, "table"),
        Box((1400.0, 4500.0), (500.0, 400.0, 1200.0), -20.0, "cabinet"))), (3000.0, 3000.0),
        lambda n: 90.0 + 360.0 * np.arange(n) / n, 3, 8, 20.0, _room_people),
    "facing": _Scene(Room(5600.0, 5000.0, 2700.0, (
        Box((2800.0, 4550.0), (900.0, 450.0, 900.0), 0.0, "sideboard"),)), (2800.0, 2500.0),
        lambda n: 180.0 + 360.0 * np.arange(n) / n, 2, 3, 20.0, _facing_people),
    # 5 x 5 m: the centre is 3.2 m from every corner, inside the NFOV depth range.
    "room4": _Scene(Room(5000.0, 5000.0, 2700.0, (
        Box((2100.0, 2800.0), (400.0, 400.0, 700.0), 30.0, "box"),
        Box((3000.0, 2100.0), (500.0, 300.0, 900.0), -15.0, "box"))), (2500.0, 2500.0),
        lambda n: 45.0 + 360.0 * np.arange(n) / n, 4, 1, 30.0, _room4_people),
    "walk": _Scene(Room(6000.0, 6000.0, 2700.0, (
        Box((3300.0, 3300.0), (400.0, 400.0, 700.0), 45.0, "box"),)), (3000.0, 3000.0),
        lambda n: np.linspace(180.0, 270.0, n) if n > 1 else np.array([225.0]),
        2, 1, 36.0, _central_people),
}


def build_scene(name: str, rng: np.random.Generator,
                sensors: int | Sequence[np.ndarray] | None = None,
                people: int | Sequence[PersonSpec] | None = None,
                seconds: float | None = None, room: Room | None = None) -> SceneSetup:
    """The set-up of scene `name` with optional overrides (see the module docstring); `room`
    replaces the scene's room (sensor placement and walkers then use it)."""
    if name not in SCENES:
        raise UsageError(f"unknown scene {name!r} (known: {', '.join(SCENES)})")
    sc = SCENES[name]
    if room is not None:
        sc = replace(sc, room=room)
    seconds = float(sc.seconds if seconds is None else seconds)
    if seconds <= 0:
        raise UsageError(f"seconds must be positive, got {seconds}")
    if sensors is None or isinstance(sensors, (int, np.integer)):
        n = sc.n_sensors if sensors is None else int(sensors)
        if not 1 <= n <= 8:
            raise UsageError(f"the simulator places 1 to 8 sensors, got {n}")
        poses = wall_mounts(sc.room, sc.angles(n), sc.center_xy, rng, target_z_mm=sc.aim_z_mm,
                            aim_xy=sc.aim_xy)
    else:
        poses = [np.asarray(T, float) for T in sensors]
        if not poses:
            raise UsageError("need at least one sensor")
    if people is None or isinstance(people, (int, np.integer)):
        n = sc.n_people if people is None else int(people)
        if not 0 <= n <= 30:
            raise UsageError(f"the simulator walks 0 to 30 people, got {n}")
        specs = sc.people(sc.room, n, seconds, rng, poses) if n else []
    else:
        specs = list(people)
    return SceneSetup(name, sc.room, poses, specs, seconds)
