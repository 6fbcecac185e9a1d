"""Named scenes: a room, where the sensors hang, who walks where, for how long.

- paper:  the source paper's set-up: 2 sensors ~90 degrees apart, one person who walks around
          for 40 % of the time, then stands beside three calibration boxes placed in line
          2.5-3 m from both sensors, facing them (standing after ~65 % of the time).
- crowd:  3 sensors around a 6 x 6 m room, 8 people wandering with pauses.
- facing: 2 sensors facing each other 5 m apart, 3 people walking between them.
- room4:  4 sensors in the corners of a 5 x 5 m room, 1 person walking in the middle
          (multi-sensor calibration).
- walk:   2 sensors ~90 degrees apart, 1 person walking 36 s (skeleton-based calibration).
- exercise:  the real exercise rig of issues 9/10: 2 sensors on stands ~45 degrees apart, 2.3-2.9
          m from one person who exercises in place for 45 s (squats, reverse lunges, arm raises,
          arm work, steps back and forth, small turns; pelvis path spread ~100 mm).
- standing:  the same rig, the person standing almost still (natural sway) for 30 s.
- exercise2: as exercise plus a second person standing and shifting ~2 m away, in the view of
          sensor0 only.
- grazing:   the same rig with the stands 80 degrees apart, the person exercising facing
          sensor0: sensor1 sees them side-on (a wrist at a grazing angle, issue 20).
- stepback:  the same rig, 2 people side by side who walk backwards and forwards and turn in
          place (seen from behind), 40 s.
- display: a wall display, 2 sensors beside it and 1 behind the people; one scripted person
          walks, looks, points with either hand, gestures without pointing and touches it
          (display.py; its truth in the script), ~60 s. display-touch / display-point: the
          same room, the person touches 4 known pixel points, or points at them from two places
          (what `kinfuse surfaces fit --touch / --point` calibrates from).
Every scene uses the basic tracking and depth models unless `tracking="realistic"` /
`depth_model="realistic"` (tracking.py, depth.py: what real k4abt and ToF depth add); the
exercise rig's room has non-planar objects (a chair, a bin, an ottoman). `sensors`, `people` and `seconds` override a scene's defaults: a count (the scene places them)
or explicit sensor poses (4x4 sensor_to_world) / PersonSpecs; `room` replaces the room.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from kinfuse.errors import UsageError
from kinfuse.record.sim import display as _display
from kinfuse.record.sim.rig import look_at, wall_mounts
from kinfuse.record.sim.scene import Box, Chair, Cylinder, Room, RoundedBox
from kinfuse.record.sim.walkers import PersonSpec, Waypoint


@dataclass
class SceneSetup:
    name: str
    room: Room
    sensor_poses: list[np.ndarray]  # sensor_to_world, mm
    people: list[PersonSpec]
    seconds: float
    tracking: str = "basic"  # the scene's body tracking model (tracking.TrackingModel.preset)
    depth: str = "basic"  # and depth model (depth.DepthModel.preset)
    script: object | None = None  # display.DisplayScript: scripted people instead of walkers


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
    # Free-standing sensors (room, n, rng) -> poses, instead of wall mounts at `angles`.
    mount: Callable[[Room, int, np.random.Generator], list[np.ndarray]] | None = None
    tracking: str = "basic"
    depth: str = "basic"
    script: Callable | None = None  # rng -> a scripted person (display.DisplayScript)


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


# -- exercise, standing, exercise2, stepback: the real two-Kinect exercise rig --------------------

# The person's spot and the direction they face (towards the rig, -y); the sensors stand on
# tripods 2.3-2.9 m in front of them, ~45 degrees apart, as in the real sets.
_EX_HOME = np.array([3000.0, 3600.0])
_EX_FACING_DEG = -90.0
_EX_ROOM = Room(6000.0, 6000.0, 2700.0, (
    Box((4700.0, 3200.0), (1200.0, 400.0, 450.0), 80.0, "bench"),
    Box((4300.0, 4500.0), (600.0, 450.0, 1100.0), -10.0, "cabinet"),
    Box((3300.0, 5500.0), (900.0, 500.0, 800.0), 0.0, "sideboard"),
), objects=(  # not everything in a real room is a plane
    Chair((1700.0, 3500.0), 100.0),
    Cylinder((4650.0, 4050.0), 160.0, 650.0, "bin"),
    RoundedBox((1500.0, 4200.0), (500.0, 500.0, 420.0), 120.0, 20.0, "ottoman"),
))


def _tripods(room, n, rng, home=_EX_HOME, spacing_deg=45.0, distance=(2300.0, 2900.0)):
    """n sensors on stands around `home`, `spacing_deg` apart, facing the person."""
    poses = []
    for i in range(n):
        ang = np.radians(_EX_FACING_DEG + spacing_deg * (i - (n - 1) / 2)
                         + rng.uniform(-3.0, 3.0))
        r = rng.uniform(*distance)
        xy = home + r * np.array([np.cos(ang), np.sin(ang)])
        xy = np.clip(xy, 250.0, [room.width_mm - 250.0, room.depth_mm - 250.0])
        aim = np.r_[home + rng.uniform(-100.0, 100.0, 2), rng.uniform(850.0, 1000.0)]
        poses.append(look_at([xy[0], xy[1], rng.uniform(1500.0, 1800.0)], aim,
                             rng.uniform(-1.5, 1.5)))
    return poses


def _rig_middle(poses) -> tuple[float, float]:
    mid = np.mean([T[:2, 3] for T in poses], axis=0)
    return float(mid[0]), float(mid[1])


def _performer(xy, activity, poses) -> PersonSpec:
    return PersonSpec(start_xy=(float(xy[0]), float(xy[1])), wander_s=0.0, activity=activity,
                      face_xy=_rig_middle(poses))


def _exercise_people(room, n, seconds, rng, poses, activity="exercise"):
    people = [_performer(_EX_HOME, activity, poses)]
    for k in range(1, n):  # more exercisers side by side, 1.2 m apart
        side = 1200.0 * ((k + 1) // 2) * (1 if k % 2 else -1)
        people.append(_performer(_EX_HOME + np.array([side, 0.0]), activity, poses))
    return people


def _standing_people(room, n, seconds, rng, poses):
    return _exercise_people(room, n, seconds, rng, poses, "stand")


def _horizontal_angle_deg(T: np.ndarray, xy) -> tuple[float, float]:
    """(angle off the optical axis in the horizontal plane, horizontal distance) of a floor point
    seen from sensor pose T."""
    axis = T[:2, 2] / np.linalg.norm(T[:2, 2])
    d = np.asarray(xy, float) - T[:2, 3]
    dist = float(np.linalg.norm(d))
    return float(np.degrees(np.arccos(np.clip(axis @ d / dist, -1.0, 1.0)))), dist


def one_view_spot(room, poses, home, radius_mm=(1500.0, 2600.0)) -> np.ndarray:
    """A free floor point ~2 m from `home` that sensor 0 sees (< 30 degrees off its axis
    horizontally, 1.3-3.4 m deep, 15 degrees or more beside the person) and no other sensor
    does: more than 45 degrees off its axis (NFOV half-angle 37.5 plus a body's width) or more
    than 4.1 m deep (NFOV depth ends at 3.86 m: no depth, no body). Ranked by the worst margin."""
    home = np.asarray(home, float)
    to_home = home - poses[0][:2, 3]
    best, best_margin = None, -np.inf
    for r in np.linspace(*radius_mm, 12):
        for a in np.radians(np.arange(0.0, 360.0, 2.0)):
            q = home + r * np.array([np.cos(a), np.sin(a)])
            if not room.is_free(q, 600.0)[0]:
                continue
            ang0, dist0 = _horizontal_angle_deg(poses[0], q)
            z0 = dist0 * np.cos(np.radians(ang0))
            to_q = q - poses[0][:2, 3]
            sep = np.degrees(np.arccos(np.clip(
                to_q @ to_home / (np.linalg.norm(to_q) * np.linalg.norm(to_home)), -1.0, 1.0)))
            if sep < 15.0:
                continue
            margins = [30.0 - ang0, (z0 - 1300.0) / 25.0, (3400.0 - z0) / 25.0]
            for T in poses[1:]:
                ang, dist = _horizontal_angle_deg(T, q)
                margins.append(max(ang - 45.0, (dist * np.cos(np.radians(ang)) - 4100.0) / 25.0))
            if min(margins) > best_margin:
                best, best_margin = q, min(margins)
    if best is None or best_margin < 0:
        raise UsageError("no floor spot seen by sensor0 only: move the sensors apart")
    return best


def _exercise2_people(room, n, seconds, rng, poses):
    people = _exercise_people(room, max(n - 1, 1), seconds, rng, poses)
    spot = one_view_spot(room, poses, _EX_HOME)
    bystander = PersonSpec(start_xy=(float(spot[0]), float(spot[1])), wander_s=0.0,
                           activity="shift", face_xy=tuple(float(v) for v in _EX_HOME))
    return people + [bystander] if n >= 2 else people


def _tripods_one_view(room, n, rng):
    """The exercise rig, drawn again (rarely needed) until a bystander spot seen by sensor0
    only exists."""
    for _ in range(20):
        poses = _tripods(room, n, rng)
        try:
            one_view_spot(room, poses, _EX_HOME)
        except UsageError:
            continue
        return poses
    return poses


def _grazing_people(room, n, seconds, rng, poses):
    # Facing sensor0 squarely: sensor1, 80 degrees round, sees them side-on (their far arm
    # behind the body, the near one at the silhouette's edge).
    face = (float(poses[0][0, 3]), float(poses[0][1, 3]))
    people = _exercise_people(room, n, seconds, rng, poses)
    return [replace(p, face_xy=face) for p in people]


_STEPBACK_HOME = np.array([3000.0, 3400.0])


def _stepback_people(room, n, seconds, rng, poses):
    # Side by side 1.3 m apart (clear of each other while turning), facing the rig.
    offsets = [0.0] if n == 1 else list(np.linspace(-650.0, 650.0, n) * (1 if n < 3 else 1.5))
    return [_performer(_STEPBACK_HOME + np.array([dx, 0.0]), "stepback", poses) for dx in offsets]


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
    "exercise": _Scene(_EX_ROOM, tuple(_EX_HOME), None, 2, 1, 45.0, _exercise_people,
                       mount=_tripods),
    "standing": _Scene(_EX_ROOM, tuple(_EX_HOME), None, 2, 1, 30.0, _standing_people,
                       mount=_tripods),
    "exercise2": _Scene(_EX_ROOM, tuple(_EX_HOME), None, 2, 2, 45.0, _exercise2_people,
                        mount=_tripods_one_view),
    "grazing": _Scene(_EX_ROOM, tuple(_EX_HOME), None, 2, 1, 45.0, _grazing_people,
                      mount=lambda room, n, rng: _tripods(room, n, rng, spacing_deg=80.0)),
    "stepback": _Scene(_EX_ROOM, tuple(_STEPBACK_HOME), None, 2, 2, 40.0, _stepback_people,
                       mount=lambda room, n, rng: _tripods(room, n, rng, _STEPBACK_HOME,
                                                           distance=(2200.0, 2500.0))),
    # a wall display (kinfuse.record.sim.display): one person walks, looks, points, touches
    "display": _Scene(_display.ROOM, (3000.0, 4000.0), None, 3, 1, 0.0,
                      lambda room, n, seconds, rng, poses: [PersonSpec(start_xy=(3000.0, 1500.0),
                                                                       wander_s=0.0)],
                      mount=lambda room, n, rng: _display.sensor_poses(n),
                      script=_display.DisplayScript),
    # the same room: the person touches, or points at from two places, 4 known pixel points
    "display-touch": _Scene(_display.ROOM, (3000.0, 4000.0), None, 3, 1, 0.0,
                            lambda room, n, seconds, rng, poses: [PersonSpec((3000.0, 3000.0),
                                                                             wander_s=0.0)],
                            mount=lambda room, n, rng: _display.sensor_poses(n),
                            script=lambda rng, s: _display.DisplayScript(rng, s, "touch")),
    "display-point": _Scene(_display.ROOM, (3000.0, 4000.0), None, 3, 1, 0.0,
                            lambda room, n, seconds, rng, poses: [PersonSpec((3000.0, 2500.0),
                                                                             wander_s=0.0)],
                            mount=lambda room, n, rng: _display.sensor_poses(n),
                            script=lambda rng, s: _display.DisplayScript(rng, s, "point")),
    # the same two with a person who points 1.5 degrees low and 2 to one side, every time
    "display-biased": _Scene(_display.ROOM, (3000.0, 4000.0), None, 3, 1, 0.0,
                             lambda room, n, seconds, rng, poses: [PersonSpec((3000.0, 1500.0),
                                                                              wander_s=0.0)],
                             mount=lambda room, n, rng: _display.sensor_poses(n),
                             script=lambda rng, s: _display.DisplayScript(
                                 rng, s, "show", _display.AIM_BIAS_DEG)),
    "display-point-biased": _Scene(_display.ROOM, (3000.0, 4000.0), None, 3, 1, 0.0,
                                   lambda room, n, seconds, rng, poses: [
                                       PersonSpec((3000.0, 2500.0), wander_s=0.0)],
                                   mount=lambda room, n, rng: _display.sensor_poses(n),
                                   script=lambda rng, s: _display.DisplayScript(
                                       rng, s, "point", _display.AIM_BIAS_DEG)),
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
    script = sc.script(rng, seconds) if sc.script is not None else None
    if script is not None and seconds is None:
        seconds = script.seconds
    seconds = float(sc.seconds if seconds is None else seconds)
    if seconds <= 0:
        raise UsageError(f"seconds must be positive, got {seconds}")
    if sensors is None or isinstance(sensors, (int, np.integer)):
        n = sc.n_sensors if sensors is None else int(sensors)
        if not 1 <= n <= 8:
            raise UsageError(f"the simulator places 1 to 8 sensors, got {n}")
        if sc.mount is not None:
            poses = sc.mount(sc.room, n, rng)
        else:
            poses = wall_mounts(sc.room, sc.angles(n), sc.center_xy, rng,
                                target_z_mm=sc.aim_z_mm, aim_xy=sc.aim_xy)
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
    return SceneSetup(name, sc.room, poses, specs, seconds, sc.tracking, sc.depth, script)
