"""People who stay in place: exercising, standing, shifting, stepping back and forth.

A person with a `PersonSpec.activity` follows a seeded program of timed events instead of the
walkers' social force. Evaluated at time t it gives the person's floor point (home plus a
displacement), heading (home heading plus turns and sway), how fast they move along their own
facing direction (signed: stepping back is negative, the gait then runs backwards) and a
`Posture`: joint angles on top of the gait model (body.pose) and which foot stays planted.

Every repetition is a raised cosine from the neutral stance and every displacement or turn a
smoothstep, so events join without jumps. Natural sway (an Ornstein-Uhlenbeck wobble of the floor
point, the trunk and the heading) runs underneath everything.

Activities, and the real behaviour each reproduces (issues 9 and 10, real two-Kinect sets):
- exercise: sets in place, 40-50 s: squats, reverse lunges, arm raises (forward or lateral),
  arm work (curls, punches), steps back and forth (hips move against the facing direction at
  0.4-0.6 m/s), small turns in place. The real sets' pelvis path spread was ~110 mm.
- stand: standing almost still: sway of a few mm and small weight shifts.
- shift: a bystander standing about, shifting weight, a small step now and then, turning a bit.
- stepback: walking backwards 0.8-1.1 m and forwards again, turning in place 90-180 degrees
  (seen from behind by every sensor: where real body tracking mirrors people).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ACTIVITIES = ("exercise", "stand", "shift", "stepback")


@dataclass
class Posture:
    """Extra joint angles (radians) over P people on top of the gait; [:, 0] left, [:, 1] right."""

    hip_flex: np.ndarray  # (P, 2) thigh flexed forward from hanging
    knee_flex: np.ndarray  # (P, 2)
    trunk_lean: np.ndarray  # (P,) forward
    arm_flex: np.ndarray  # (P, 2) shoulder flexion forward (relative to the trunk)
    arm_abduct: np.ndarray  # (P, 2) shoulder abduction, outwards
    elbow_flex: np.ndarray  # (P, 2)
    plant: np.ndarray  # (P, 2) weight of each ankle kept over the floor point (0 when walking)

    @classmethod
    def zeros(cls, P: int) -> Posture:
        z2 = np.zeros((P, 2))
        return cls(z2.copy(), z2.copy(), np.zeros(P), z2.copy(), z2.copy(), z2.copy(), z2.copy())

    def copy(self) -> Posture:
        return Posture(*(np.array(getattr(self, k)) for k in self.__dataclass_fields__))


@dataclass(frozen=True)
class _Rep:
    """One repetition of an exercise from t0 for `period_s`, peaking halfway."""

    t0: float
    period_s: float
    kind: str  # squat, lunge, raise, lateral, curl, punch
    amount: float  # depth / amplitude, 0..1 or radians
    side: int = 0  # lunges, punches, one-arm curls: 0 left, 1 right; -1 both


@dataclass(frozen=True)
class _Move:
    """Displacement (forward, left) mm in the home frame, or a turn (radians), over t0..t0+T."""

    t0: float
    duration_s: float
    delta: tuple[float, float, float]  # forward mm, left mm, turn rad


@dataclass
class Sample:
    """One person at one instant, in the home frame."""

    offset_mm: np.ndarray  # (2,) forward, left from home
    turn_rad: float
    posture: dict[str, np.ndarray]  # Posture fields for this person


def _raised_cos(tau):
    return 0.5 - 0.5 * np.cos(2 * np.pi * np.clip(tau, 0.0, 1.0))


def _smoothstep(tau):
    x = np.clip(tau, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _peak_speed_duration(distance_mm: float, peak_mm_s: float) -> float:
    """A smoothstep move's duration whose peak speed is `peak_mm_s` (peak = 1.5 x mean)."""
    return 1.5 * abs(distance_mm) / peak_mm_s


class Program:
    """The timed events of one person's activity; `at(t)` evaluates them."""

    def __init__(self, activity: str, seconds: float, rng: np.random.Generator):
        if activity not in ACTIVITIES:
            raise ValueError(f"unknown activity {activity!r} (known: {', '.join(ACTIVITIES)})")
        self.activity = activity
        self.reps: list[_Rep] = []
        self.moves: list[_Move] = []
        getattr(self, f"_plan_{activity}")(float(seconds), rng)

    # -- plans -----------------------------------------------------------------------------------

    def _plan_exercise(self, seconds, rng):
        t = float(rng.uniform(0.5, 1.5))
        while t < seconds:
            # Legs, a step back, arms, legs, a turn, arms: a short recording has some of each.
            legs, arms = list(rng.permutation(["squats", "lunges"])), \
                list(rng.permutation(["raises", "arm_work"]))
            for block in (legs[0], "step", arms[0], legs[1], "turn", arms[1]):
                t = getattr(self, f"_block_{block}")(t, rng)
                t += float(rng.uniform(0.8, 2.0))  # rest between blocks
                if t >= seconds:
                    break

    def _block_squats(self, t, rng):
        period = float(rng.uniform(2.0, 2.6))
        for _ in range(int(rng.integers(3, 5))):
            self.reps.append(_Rep(t, period, "squat", float(rng.uniform(0.35, 0.65))))
            t += period
        return t

    def _block_lunges(self, t, rng):
        period = float(rng.uniform(2.2, 2.8))
        side = int(rng.integers(0, 2))
        for _ in range(int(rng.integers(2, 5))):
            self.reps.append(_Rep(t, period, "lunge", float(rng.uniform(0.5, 0.8)), side))
            side = 1 - side
            t += period
        return t

    def _block_raises(self, t, rng):
        period = float(rng.uniform(2.0, 2.5))
        kind = "raise" if rng.random() < 0.5 else "lateral"
        for _ in range(int(rng.integers(3, 5))):
            self.reps.append(_Rep(t, period, kind, float(rng.uniform(0.75, 1.0)), -1))
            t += period
        return t

    def _block_arm_work(self, t, rng):
        if rng.random() < 0.5:
            period = float(rng.uniform(1.2, 1.6))
            both = rng.random() < 0.5
            for k in range(int(rng.integers(4, 7))):
                self.reps.append(_Rep(t, period, "curl", float(rng.uniform(0.8, 1.0)),
                                      -1 if both else k % 2))
                t += period
        else:
            period = float(rng.uniform(0.8, 1.1))
            for k in range(int(rng.integers(6, 9))):
                self.reps.append(_Rep(t, period, "punch", float(rng.uniform(0.8, 1.0)), k % 2))
                t += period * 0.6  # punches overlap: one arm goes out as the other returns
            t += period * 0.4
        return t

    def _block_step(self, t, rng):
        """Step back and forth: back 0.25-0.4 m at a 0.4-0.6 m/s peak, a moment, forward again."""
        dist = float(rng.uniform(250.0, 400.0))
        t = self._move(t, -dist, 0.0, 0.0, float(rng.uniform(400.0, 600.0)))
        t += float(rng.uniform(0.3, 1.0))
        return self._move(t, dist, 0.0, 0.0, float(rng.uniform(400.0, 600.0)))

    def _block_turn(self, t, rng):
        angle = float(np.radians(rng.uniform(20.0, 50.0))) * (1 if rng.random() < 0.5 else -1)
        t = self._turn(t, angle, float(rng.uniform(1.0, 1.5)))
        t += float(rng.uniform(1.0, 2.5))
        return self._turn(t, -angle, float(rng.uniform(1.0, 1.5)))

    def _plan_stand(self, seconds, rng):
        t = float(rng.uniform(1.0, 4.0))
        while t < seconds:  # weight shifts from foot to foot: the floor point moves 20-40 mm
            side = float(rng.uniform(20.0, 40.0)) * (1 if rng.random() < 0.5 else -1)
            self.moves.append(_Move(t, 1.2, (0.0, side, 0.0)))
            t += 1.2 + float(rng.uniform(3.0, 8.0))
            self.moves.append(_Move(t, 1.2, (0.0, -side, 0.0)))
            t += 1.2 + float(rng.uniform(3.0, 8.0))

    def _plan_shift(self, seconds, rng):
        t = float(rng.uniform(0.5, 2.0))
        pos = np.zeros(2)
        while t < seconds:
            r = rng.random()
            if r < 0.4:  # a small step, staying within ~150 mm of the spot
                d = rng.normal(0.0, 90.0, 2) - 0.7 * pos
                pos += d
                t = self._move(t, float(d[0]), float(d[1]), 0.0, float(rng.uniform(300.0, 500.0)))
            elif r < 0.7:
                angle = float(np.radians(rng.uniform(-40.0, 40.0)))
                t = self._turn(t, angle, float(rng.uniform(1.0, 2.0)))
                t += float(rng.uniform(1.0, 4.0))
                t = self._turn(t, -angle, float(rng.uniform(1.0, 2.0)))
            else:
                side = float(rng.uniform(-40.0, 40.0))
                self.moves.append(_Move(t, 1.0, (0.0, side, 0.0)))
                pos[1] += side
                t += 1.0
            t += float(rng.uniform(1.0, 4.0))

    def _plan_stepback(self, seconds, rng):
        t = float(rng.uniform(0.3, 1.0))
        while t < seconds:
            dist = float(rng.uniform(800.0, 1100.0))
            t = self._move(t, -dist, 0.0, 0.0, float(rng.uniform(400.0, 600.0)))
            t += float(rng.uniform(0.3, 1.2))
            t = self._move(t, dist, 0.0, 0.0, float(rng.uniform(600.0, 1000.0)))
            t += float(rng.uniform(0.3, 1.2))
            angle = float(np.radians(rng.uniform(90.0, 180.0))) * (1 if rng.random() < 0.5 else -1)
            t = self._turn(t, angle, float(rng.uniform(1.2, 2.2)))
            t += float(rng.uniform(1.0, 3.0))
            t = self._turn(t, -angle, float(rng.uniform(1.2, 2.2)))
            t += float(rng.uniform(0.3, 1.2))

    def _move(self, t, fwd_mm, left_mm, turn_rad, peak_mm_s) -> float:
        T = _peak_speed_duration(float(np.hypot(fwd_mm, left_mm)), peak_mm_s)
        self.moves.append(_Move(t, T, (fwd_mm, left_mm, turn_rad)))
        return t + T

    def _turn(self, t, angle_rad, duration_s) -> float:
        self.moves.append(_Move(t, duration_s, (0.0, 0.0, angle_rad)))
        return t + duration_s

    # -- evaluation ------------------------------------------------------------------------------

    def at(self, t: float) -> Sample:
        off, turn = np.zeros(2), 0.0
        for m in self.moves:
            if t <= m.t0:
                continue
            f = float(_smoothstep((t - m.t0) / m.duration_s))
            off += f * np.array(m.delta[:2])
            turn += f * m.delta[2]
        p = {k: np.zeros(2) for k in ("hip_flex", "knee_flex", "arm_flex", "arm_abduct",
                                      "elbow_flex")}
        p["trunk_lean"] = np.zeros(())
        plant = np.array([0.5, 0.5])
        d = np.radians
        for r in self.reps:
            if not r.t0 < t < r.t0 + r.period_s:
                continue
            s = float(_raised_cos((t - r.t0) / r.period_s)) * r.amount
            if r.kind == "squat":  # thighs forward, shins back, hips back over planted feet
                p["hip_flex"] += d(100.0) * s
                p["knee_flex"] += d(135.0) * s
                p["trunk_lean"] = p["trunk_lean"] + d(45.0) * s
                p["arm_flex"] += d(80.0) * s + d(45.0) * s  # arms held forward, level
            elif r.kind == "lunge":  # reverse lunge: leg `side` goes back, the other stays
                back, front = r.side, 1 - r.side
                p["hip_flex"][front] += d(85.0) * s
                p["knee_flex"][front] += d(95.0) * s
                p["hip_flex"][back] += -d(30.0) * s
                p["knee_flex"][back] += d(80.0) * s
                p["trunk_lean"] = p["trunk_lean"] + d(8.0) * s
                p["elbow_flex"] += d(70.0) * s  # hands to the hips
                p["arm_abduct"] += d(25.0) * s
                plant = np.where(np.arange(2) == front, 1.0, 0.0)
            elif r.kind == "raise":
                p["arm_flex"] += d(170.0) * s
            elif r.kind == "lateral":
                p["arm_abduct"] += d(150.0) * s
            elif r.kind == "curl":
                sides = [0, 1] if r.side < 0 else [r.side]
                p["elbow_flex"][sides] += d(130.0) * s
            elif r.kind == "punch":  # the arm shoots forward to shoulder height and back
                u = s / r.amount
                p["arm_flex"][r.side] += d(85.0) * s
                p["elbow_flex"][r.side] += d(150.0) * u * (1.0 - u)
        p["plant"] = plant
        return Sample(off, turn, p)


@dataclass
class _Sway:
    """Natural postural sway: a smoothed OU wobble of the floor point (mm), trunk lean and
    heading (rad); the second stage low-passes the first, so the body drifts, never jitters."""

    sigma: np.ndarray  # (4,) forward mm, left mm, lean rad, heading rad
    tau_s: np.ndarray  # (4,)
    x: np.ndarray
    y: np.ndarray
    smooth_s: float = 0.5

    @classmethod
    def standard(cls) -> _Sway:
        # Quiet standing: centre-of-pressure sway of 5-10 mm rms over seconds (posturography).
        return cls(np.array([7.0, 5.0, np.radians(1.0), np.radians(1.5)]),
                   np.array([1.5, 1.5, 2.0, 3.0]), np.zeros(4), np.zeros(4))

    def step(self, dt_s: float, noise: np.ndarray) -> np.ndarray:
        a = np.exp(-dt_s / self.tau_s)
        self.x = self.x * a + self.sigma * np.sqrt(1 - a * a) * noise
        self.y = self.y + (self.x - self.y) * (dt_s / self.smooth_s)
        return self.y


class Performers:
    """Every person with an activity, stepped once per frame by the crowd (walkers.Crowd)."""

    def __init__(self, indices, activities, homes_xy, home_headings, seconds: float,
                 rng: np.random.Generator, dt_s: float):
        self.indices = np.asarray(indices, int)
        self.programs = [Program(a, seconds, rng) for a in activities]
        self.sways = [_Sway.standard() for _ in activities]
        self.home = np.asarray(homes_xy, float).reshape(-1, 2)
        self.home_heading = np.asarray(home_headings, float)
        self.rng, self.dt_s = rng, dt_s

    def at(self, t_s: float) -> tuple[np.ndarray, np.ndarray, list[dict]]:
        """Floor points (N, 2), headings (N,) and posture dicts of the performers at t_s."""
        n = len(self.programs)
        noise = self.rng.standard_normal((n, 4))  # fixed shape every frame
        xy, heading, postures = np.zeros((n, 2)), np.zeros(n), []
        for i, (prog, sway) in enumerate(zip(self.programs, self.sways, strict=True)):
            s = prog.at(t_s)
            w = sway.step(self.dt_s, noise[i])
            h = self.home_heading[i]
            f = np.array([np.cos(h), np.sin(h)])
            left = np.array([-f[1], f[0]])
            off = s.offset_mm + w[:2]
            xy[i] = self.home[i] + off[0] * f + off[1] * left
            heading[i] = h + s.turn_rad + w[3]
            s.posture["trunk_lean"] = s.posture["trunk_lean"] + w[2]
            postures.append(s.posture)
        return xy, heading, postures
