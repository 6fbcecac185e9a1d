"""People moving on the floor: waypoints, pauses, a social-force model to avoid each other.

Each person follows a `PersonSpec`: wander between random free waypoints for `wander_s` seconds,
then walk the scripted `route`, then stand at its last point; or, with an `activity`, stay at
`start_xy` facing `face_xy` and perform it (exercise.py: exercising, standing, stepping back). A `Crowd` steps everyone at the
body-stream rate and exposes floor position, velocity, heading and gait phase as arrays over
people; the body model (body.py) turns that into joints. Units: mm, seconds, radians.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from kinfuse.record.sim.exercise import Performers, Posture
from kinfuse.record.sim.scene import Room

RADIUS_MM = 260.0  # a person's footprint for avoidance
ARRIVE_MM = 200.0  # a waypoint counts as reached within this distance


@dataclass(frozen=True)
class Waypoint:
    """Walk to (x, y), stay `pause_s` there (inf: for good) facing `face_xy` when given."""

    x: float
    y: float
    pause_s: float = 0.0
    face_xy: tuple[float, float] | None = None


@dataclass(frozen=True)
class PersonSpec:
    """How one person moves. `height_mm` None draws one from the seed."""

    start_xy: tuple[float, float]
    route: tuple[Waypoint, ...] = ()
    wander_s: float = float("inf")  # random waypoints for this long before the route
    speed_mm_s: float = 1200.0
    height_mm: float | None = None
    start_heading_deg: float = 0.0
    pause_range_s: tuple[float, float] = (0.5, 3.0)  # pauses at random waypoints
    wander_region: tuple[float, float, float, float] | None = None  # x0, y0, x1, y1 mm
    activity: str | None = None  # exercise.ACTIVITIES: perform in place instead of walking
    face_xy: tuple[float, float] | None = None  # where a performer faces at home


@dataclass
class CrowdState:
    """Everyone at one instant (arrays over P people)."""

    xy_mm: np.ndarray  # (P, 2)
    velocity_mm_s: np.ndarray  # (P, 2)
    heading_rad: np.ndarray  # (P,) direction the body faces, from +x towards +y
    phase_rad: np.ndarray  # (P,) gait cycle phase
    gait_amp: np.ndarray  # (P,) 0 standing .. 1 walking at full speed
    posture: Posture | None = None  # exercise poses; None when nobody performs


@dataclass
class _Goal:
    target: np.ndarray
    pause_s: float
    face_xy: tuple[float, float] | None
    random: bool
    waited_s: float = 0.0
    walking_s: float = 0.0
    arrived: bool = False


@dataclass
class Crowd:
    """The social-force crowd. Deterministic given `rng`; call `step()` once per frame."""

    room: Room
    people: list[PersonSpec]
    rng: np.random.Generator
    dt_s: float = 1 / 30
    stride_mm: np.ndarray | None = None  # (P,) full gait cycle length, set by the body model
    t_s: float = 0.0
    seconds: float = 60.0  # how long performers' programs run
    _goals: list[_Goal] = field(default_factory=list, init=False)
    _route_pos: list[int] = field(default_factory=list, init=False)

    def __post_init__(self):
        P = len(self.people)
        self.xy = np.array([p.start_xy for p in self.people], dtype=float).reshape(P, 2)
        self.vel = np.zeros((P, 2))
        self.heading = np.radians([p.start_heading_deg for p in self.people]).astype(float)
        self.phase = self.rng.uniform(0, 2 * np.pi, P)
        self.amp = np.zeros(P)
        self.v0 = np.array([p.speed_mm_s for p in self.people], dtype=float)
        if self.stride_mm is None:
            self.stride_mm = np.full(P, 1400.0)
        self._route_pos = [0] * P
        self._goals = [self._next_goal(i) for i in range(P)]
        self.performers = None
        self.posture = None
        acts = [i for i, p in enumerate(self.people) if p.activity]
        if acts:  # their own generator: the walkers' draws stay as they were
            rng = np.random.default_rng(self.rng.integers(2**63))
            headings = []
            for i in acts:
                face = self.people[i].face_xy
                d = (np.subtract(face, self.xy[i]) if face is not None else
                     np.array([np.cos(self.heading[i]), np.sin(self.heading[i])]))
                headings.append(float(np.arctan2(d[1], d[0])))
            self.performers = Performers(acts, [self.people[i].activity for i in acts],
                                         self.xy[acts], headings, self.seconds, rng, self.dt_s)
            self.heading[acts] = headings
            self.posture = Posture.zeros(P)

    def state(self) -> CrowdState:
        return CrowdState(self.xy.copy(), self.vel.copy(), self.heading.copy(),
                          self.phase.copy(), self.amp.copy(),
                          None if self.posture is None else self.posture.copy())

    # -- goals -----------------------------------------------------------------------------------

    def _next_goal(self, i: int) -> _Goal:
        spec = self.people[i]
        if spec.activity:  # performers are moved by their program (exercise.py)
            return _Goal(self.xy[i].copy(), float("inf"), None, False, arrived=True)
        if self.t_s < spec.wander_s:
            p = self.room.random_free_point(self.rng, 600.0, spec.wander_region)
            return _Goal(p, float(self.rng.uniform(*spec.pause_range_s)), None, True)
        k = self._route_pos[i]
        if k < len(spec.route):
            self._route_pos[i] = k + 1
            wp = spec.route[k]
            return _Goal(np.array([wp.x, wp.y], float), wp.pause_s, wp.face_xy, False)
        # Route finished (or empty and no wandering): stand where we are.
        return _Goal(self.xy[i].copy(), float("inf"), None, False, arrived=True)

    def _update_goals(self):
        for i, g in enumerate(self._goals):
            spec = self.people[i]
            if g.random and self.t_s >= spec.wander_s:  # wandering is over: on to the route
                self._goals[i] = self._next_goal(i)
                continue
            if not g.arrived:
                g.walking_s += self.dt_s
                close = np.linalg.norm(g.target - self.xy[i]) < ARRIVE_MM
                # A random waypoint blocked by others for long is given up.
                if close or (g.random and g.walking_s > 20.0):
                    g.arrived = True
                continue
            g.waited_s += self.dt_s
            if g.waited_s >= g.pause_s:
                self._goals[i] = self._next_goal(i)

    # -- dynamics --------------------------------------------------------------------------------

    def step(self) -> CrowdState:
        """Advance one frame and return the new state."""
        dt = self.dt_s
        self._update_goals()
        targets = np.array([g.target for g in self._goals], float).reshape(-1, 2)  # 0 people too
        moving = np.array([not g.arrived for g in self._goals])
        to_goal = targets - self.xy
        dist = np.linalg.norm(to_goal, axis=1)
        e = to_goal / np.maximum(dist, 1e-9)[:, None]
        # Slow down over the last 800 mm and brake hard on arrival, to stop at the waypoint.
        v_des = e * (self.v0 * np.clip(dist / 800.0, 0.15, 1.0))[:, None] * moving[:, None]
        # Standing people hold their ground: only walkers are pushed by others and by walls.
        push = (self._people_force() + self._obstacle_force(e, dist)) * moving[:, None]
        tau = np.where(moving, 0.5, 0.25)[:, None]
        force = (v_des - self.vel) / tau + push
        self.vel = self.vel + force * dt
        speed = np.linalg.norm(self.vel, axis=1)
        vmax = 1.3 * self.v0
        self.vel *= np.minimum(1.0, vmax / np.maximum(speed, 1e-9))[:, None]
        self.xy = self.xy + self.vel * dt
        speed = np.linalg.norm(self.vel, axis=1)
        self._turn(speed, moving)
        self.amp += (np.clip(speed / 1200.0, 0.0, 1.0) - self.amp) * min(1.0, dt / 0.3)
        self.phase = (self.phase + 2 * np.pi * speed * dt / self.stride_mm) % (2 * np.pi)
        self.t_s += dt
        if self.performers is not None:
            self._perform()
        return self.state()

    def _perform(self):
        """Performers: floor point, heading and posture from their programs; the gait runs with
        the speed along the facing direction (backwards when stepping back)."""
        dt, idx = self.dt_s, self.performers.indices
        xy, heading, postures = self.performers.at(self.t_s)
        vel = (xy - self.xy[idx]) / dt
        f = np.stack([np.cos(heading), np.sin(heading)], axis=1)
        v_fwd = np.sum(vel * f, axis=1)
        speed = np.linalg.norm(vel, axis=1)
        # Small steps and sway are not gait: only a real step (> 150 mm/s) swings the legs.
        target = np.clip((speed - 150.0) / 1050.0, 0.0, 1.0)
        amp = self.amp[idx] + (target - self.amp[idx]) * min(1.0, dt / 0.2)
        self.phase[idx] = (self.phase[idx] + 2 * np.pi * v_fwd * dt / self.stride_mm[idx]) \
            % (2 * np.pi)
        self.xy[idx], self.vel[idx], self.heading[idx], self.amp[idx] = xy, vel, heading, amp
        P = self.posture
        for n, (i, p) in enumerate(zip(idx, postures, strict=True)):
            for k, v in p.items():
                getattr(P, k)[i] = v
            P.plant[i] = p["plant"] * (1.0 - amp[n])  # walking: the legs swing, nothing planted

    def _turn(self, speed: np.ndarray, moving: np.ndarray):
        """Face along the velocity when walking, towards `face_xy` (if any) when standing."""
        desired = self.heading.copy()
        walking = speed > 250.0
        desired[walking] = np.arctan2(self.vel[walking, 1], self.vel[walking, 0])
        for i, g in enumerate(self._goals):
            if not walking[i] and g.arrived and g.face_xy is not None:
                d = np.asarray(g.face_xy) - self.xy[i]
                desired[i] = np.arctan2(d[1], d[0])
        diff = (desired - self.heading + np.pi) % (2 * np.pi) - np.pi
        max_turn = np.radians(200.0) * self.dt_s
        self.heading = self.heading + np.clip(diff * 0.25, -max_turn, max_turn)

    def _people_force(self) -> np.ndarray:
        P = len(self.xy)
        if P < 2:
            return np.zeros((P, 2))
        d = self.xy[:, None, :] - self.xy[None, :, :]  # (P, P, 2) from j to i
        dist = np.linalg.norm(d, axis=2)
        np.fill_diagonal(dist, np.inf)
        n = d / np.where(np.isfinite(dist), dist, 1.0)[..., None]
        mag = 2500.0 * np.exp((2 * RADIUS_MM - dist) / 350.0)
        # People react mostly to whoever is ahead of them.
        speed = np.linalg.norm(self.vel, axis=1)
        fwd = self.vel / np.maximum(speed, 1e-9)[:, None]
        cos = -np.einsum("ijk,ik->ij", n, fwd)
        weight = np.where(speed[:, None] > 1e-6, 0.4 + 0.6 * (1 + cos) / 2, 1.0)
        return np.sum((mag * weight)[..., None] * n, axis=1)

    def _obstacle_force(self, goal_dir: np.ndarray, goal_dist: np.ndarray) -> np.ndarray:
        """Repulsion from walls and boxes, plus a push around a box standing between a walker
        and their goal (plain repulsion traps them in front of it). Walkers always pass boxes
        anticlockwise, so the push never flips sides and they cannot dither."""
        clear, dirs = self.room.obstacle_push(self.xy, RADIUS_MM)
        mag = 2000.0 * np.exp(-np.maximum(clear, -200.0) / 150.0)
        tangent = np.stack([-dirs[..., 1], dirs[..., 0]], axis=2)
        blocking = np.maximum(0.0, -np.einsum("pkc,pc->pk", dirs, goal_dir))
        blocking *= goal_dist[:, None] > clear + RADIUS_MM  # the box is before the goal
        blocking[:, :4] = 0.0  # walls: goals are never behind them
        slide = 2.0 * mag * blocking
        return np.sum(mag[..., None] * dirs + slide[..., None] * tangent, axis=1)
