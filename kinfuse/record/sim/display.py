"""The display scene: a wall display, sensors beside it and behind the people, and a person
who walks to places, turns to the display, looks at it, points at targets with either hand (a
person's aiming error of about a degree), lowers the arm, walks up and touches it, and gestures
without pointing (waves, scratches the head, puts the hands on the hips, swings the arms
walking). Everything is scripted from the seed, so the truth is known exactly:

per master frame and person (`DisplayScript.truth`): the pointing target (surface px), the true
skeleton's eye-fingertip hit (eyes' midpoint through HANDTIP), the head-ray hit (eyes' midpoint
along ears' midpoint -> nose), the touched point, the pelvis's distance to the display's plane,
whether the person walks, and the frames an arm moves into or out of a point or a touch.

The script replaces the crowd (walkers) for this scene only: body.pose() still builds every
joint from the gait and heading, and the arm and face joints are then set here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kinfuse.record.sim.body import BodyShapes
from kinfuse.record.sim.rig import FPS, look_at
from kinfuse.record.sim.scene import Room
from kinfuse.record.sim.walkers import CrowdState
from kinfuse.skeleton import K4ABT32

_I = {n: i for i, n in enumerate(K4ABT32.joint_names)}
ROOM = Room(6000.0, 6000.0, 2700.0, ())
WALL_Y = 5950.0  # the display hangs on the wall at y = 6000, its glass 50 mm off it
# 2.0 x 1.125 m (a 90" 16:9 panel), bottom edge 0.9 m above the floor, centred at x = 3 m
DISPLAY_CORNERS = np.array([[2000.0, WALL_Y, 2025.0], [4000.0, WALL_Y, 2025.0],
                            [4000.0, WALL_Y, 900.0], [2000.0, WALL_Y, 900.0]])
DISPLAY_PIXELS = (3840, 2160)
RAISE_S = 0.5  # raising an arm to point or touch, and lowering it
AIM_ERROR_DEG = 1.0  # per axis, drawn per pointing hold
AIM_BIAS_DEG = (-1.5, 2.0)  # pitch, yaw: the biased scenes' person's systematic offset
SPEED_MM_S = 1200.0
CAL_PX = [(400.0, 300.0), (3440.0, 300.0), (3440.0, 1860.0), (400.0, 1860.0)]  # calibration
FACE = [_I[n] for n in ("NOSE", "EYE_LEFT", "EYE_RIGHT", "EAR_LEFT", "EAR_RIGHT", "HEAD")]


def sensor_poses(n: int = 3) -> list[np.ndarray]:
    """Two sensors high in the corners beside the display wall, looking into the room (people
    facing the display seen from the front, diagonally; at the display from the side), a third
    behind the people (seen from behind). NFOV depth ends at 3.86 m: everyone the script puts
    1.5-3 m from the display is within it for at least two of them."""
    poses = [look_at([300.0, 5600.0, 1900.0], [3000.0, 3800.0, 1000.0]),
             look_at([5700.0, 5600.0, 1900.0], [3000.0, 3800.0, 1000.0]),
             look_at([3000.0, 1100.0, 2000.0], [3000.0, 4200.0, 1000.0])]
    return poses[:n]


def display_px(point_mm) -> np.ndarray:
    """Pixels of a point on the display's plane (TL origin, u to TR, v to BL)."""
    tl, tr, _, bl = DISPLAY_CORNERS
    u, v = tr - tl, bl - tl
    d = np.asarray(point_mm, float) - tl
    return np.array([d @ u / (u @ u) * DISPLAY_PIXELS[0], d @ v / (v @ v) * DISPLAY_PIXELS[1]])


def display_point(px) -> np.ndarray:
    tl, tr, _, bl = DISPLAY_CORNERS
    return tl + (tr - tl) * px[0] / DISPLAY_PIXELS[0] + (bl - tl) * px[1] / DISPLAY_PIXELS[1]


def ray_hit(origin, direction):
    """(px, mm) where a ray meets the display rectangle, or None (the sim's own geometry)."""
    tl, tr, _, bl = DISPLAY_CORNERS
    n = np.array([0.0, -1.0, 0.0])
    den = direction @ n
    if abs(den) < 1e-9:
        return None
    t = (tl - origin) @ n / den
    if t <= 0:
        return None
    p = origin + t * direction
    px = display_px(p)
    if not (0 <= px[0] <= DISPLAY_PIXELS[0] and 0 <= px[1] <= DISPLAY_PIXELS[1]):
        return None
    return px, p


@dataclass
class _Act:
    kind: str  # point, touch, wave, hips, scratch
    hand: int  # 0 left, 1 right
    t0: float
    t1: float  # the arm is back at rest at t1
    target: np.ndarray | None = None  # world mm: the aim point (with the aiming error)
    target_px: np.ndarray | None = None  # the intended target's px


@dataclass
class _Track:
    times: list = field(default_factory=list)
    xy: list = field(default_factory=list)
    heading: list = field(default_factory=list)
    acts: list = field(default_factory=list)
    looks: list = field(default_factory=list)  # (t0, t1, world point)


def _smooth(x: float) -> float:
    x = min(max(x, 0.0), 1.0)
    return x * x * (3 - 2 * x)


class DisplayScript:
    """One person's choreography (drawn from rng) and the per-frame truth it implies."""

    def __init__(self, rng: np.random.Generator, seconds: float | None = None,
                 mode: str = "show", aim_bias_deg=(0.0, 0.0)):
        """aim_bias_deg: (pitch, yaw) every pointing of this person is off by, on top of the
        per-hold error: people point with a systematic offset (Mayer et al., CHI 2015)."""
        self.rng = rng
        self.aim_bias = np.radians(np.asarray(aim_bias_deg, float))
        self.track = _Track()
        {"show": self._build, "touch": self._build_touch, "point": self._build_point}[mode]()
        self.seconds = self.track.times[-1] if seconds is None else seconds
        self.truth: list[list[dict]] = []
        self._phase = 0.0

    # -- choreography ------------------------------------------------------------------------

    def _add(self, t, xy, heading):
        tr = self.track
        tr.times.append(t)
        tr.xy.append(np.asarray(xy, float))
        tr.heading.append(float(heading))

    def _walk(self, t, xy, to):
        d = np.asarray(to, float) - xy
        dist = float(np.linalg.norm(d))
        h = float(np.arctan2(d[1], d[0]))
        t = self._turn(t, xy, h)
        t += dist / SPEED_MM_S
        self._add(t, to, h)
        return t, np.asarray(to, float)

    def _turn(self, t, xy, heading):
        h0 = self.track.heading[-1]
        dh = (heading - h0 + np.pi) % (2 * np.pi) - np.pi
        t += 0.3 + 0.5 * abs(dh) / np.pi
        self._add(t, xy, h0 + dh)
        return t

    def _stand(self, t, xy, seconds):
        t += seconds
        self._add(t, xy, self.track.heading[-1])
        return t

    def _aim(self, px) -> np.ndarray:
        return display_point(px)

    def _build(self):
        rng = self.rng
        face = np.pi / 2  # toward +y: the display
        t = 0.0
        xy = np.array([rng.uniform(1200, 4800), rng.uniform(1300, 1700)])
        self._add(t, xy, rng.uniform(-np.pi, np.pi))
        spots = [np.array([rng.uniform(2200, 3800), WALL_Y - d])
                 for d in (rng.uniform(2300, 3000), rng.uniform(1500, 2200))]
        for n, spot in enumerate(spots):
            t, xy = self._walk(t, xy, spot)
            t = self._turn(t, xy, face)
            centre = display_point([1920, 1080])
            self.track.looks.append((t, t + 1.5, centre))
            t = self._stand(t, xy, 1.5)
            gestures = [("point", 1), ("point", 0), ("point", 1)] if n == 0 else \
                [("point", 0), ("point", 1), ("point", 0)]
            extras = [("wave", 1), ("hips", 0), ("scratch", 0)] if n == 0 else \
                [("scratch", 1), ("wave", 0), ("hips", 0)]
            for (kind, hand), (xkind, xhand) in zip(gestures, extras, strict=True):
                px = np.array([rng.uniform(300, 3540), rng.uniform(250, 1910)])
                goal = self._aim(px)
                self.track.looks.append((t, t + 3.0, goal))
                hold = rng.uniform(1.2, 2.0)
                t1 = t + 2 * RAISE_S + hold
                self.track.acts.append(_Act(kind, hand, t, t1, goal, px))
                t = self._stand(t, xy, t1 - t + 0.4)
                t1 = t + rng.uniform(1.5, 2.5)
                self.track.acts.append(_Act(xkind, xhand, t, t1))
                t = self._stand(t, xy, t1 - t + 0.4)
        # walk up to the display and touch it, with either hand
        spot = np.array([rng.uniform(2500, 3500), WALL_Y - 480.0])
        t, xy = self._walk(t, xy, spot)
        t = self._turn(t, xy, face)
        for hand in (1, 0):
            side = 1 if hand == 0 else -1  # a left hand touches a little to the left
            px = np.array([display_px([xy[0] - side * 200.0, WALL_Y, 0])[0]
                           + rng.uniform(-150, 150), rng.uniform(900, 1700)])
            px[0] = np.clip(px[0], 100, 3740)
            goal = display_point(px)
            self.track.looks.append((t, t + 2.5, goal))
            t1 = t + 2 * RAISE_S + rng.uniform(0.8, 1.4)
            self.track.acts.append(_Act("touch", hand, t, t1, goal, px))
            t = self._stand(t, xy, t1 - t + 0.5)
        t, xy = self._walk(t, xy, [rng.uniform(2000, 4000), 2000.0])
        t = self._stand(t, xy, 0.5)

    def _build_touch(self):
        """Calibration by touch: the corners' neighbourhood (CAL_PX), right hand, in order."""
        rng, face = self.rng, np.pi / 2
        xy = np.array([3000.0, 3000.0])
        self._add(0.0, xy, face)
        t = 0.0
        for px in CAL_PX:
            spot = np.array([display_point(px)[0] + rng.uniform(-100, 100) + 150.0,
                             WALL_Y - 480.0])
            t, xy = self._walk(t, xy, spot)
            t = self._turn(t, xy, face)
            goal = display_point(px)
            self.track.looks.append((t, t + 2.5, goal))
            t1 = t + 2 * RAISE_S + rng.uniform(1.0, 1.4)
            self.track.acts.append(_Act("touch", 1, t, t1, goal, np.array(px, float)))
            t = self._stand(t, xy, t1 - t + 0.5)
        t, xy = self._walk(t, xy, [3000.0, 3000.0])
        self._stand(t, xy, 0.5)

    def _build_point(self):
        """Calibration by pointing: CAL_PX in order from two places, right hand."""
        rng, face = self.rng, np.pi / 2
        xy = np.array([3000.0, 2500.0])
        self._add(0.0, xy, face)
        t = 0.0
        for place in ([rng.uniform(2000, 2400), WALL_Y - rng.uniform(2300, 2700)],
                      [rng.uniform(3600, 4000), WALL_Y - rng.uniform(1500, 1900)]):
            t, xy = self._walk(t, xy, place)
            t = self._turn(t, xy, face)
            for px in CAL_PX:
                goal = display_point(px)
                self.track.looks.append((t, t + 2.5, goal))
                t1 = t + 2 * RAISE_S + rng.uniform(1.2, 1.6)
                self.track.acts.append(_Act("point", 1, t, t1, goal, np.array(px, float)))
                t = self._stand(t, xy, t1 - t + 0.5)
        self._stand(t, xy, 0.5)

    # -- per frame ---------------------------------------------------------------------------

    def state(self, k: int, shapes: BodyShapes) -> CrowdState:
        tr = self.track
        t = k / FPS
        times = np.array(tr.times)
        i = int(np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 1))
        j = min(i + 1, len(times) - 1)
        a = 0.0 if j == i or times[j] == times[i] else (t - times[i]) / (times[j] - times[i])
        a = min(max(a, 0.0), 1.0)
        xy = tr.xy[i] + a * (tr.xy[j] - tr.xy[i])
        h = tr.heading[i] + a * (tr.heading[j] - tr.heading[i])
        span = times[j] - times[i]
        speed = float(np.linalg.norm(tr.xy[j] - tr.xy[i]) / span) if span > 0 and a < 1 else 0.0
        self._phase += 2 * np.pi * speed / FPS / float(shapes.stride_mm[0])
        amp = min(speed / SPEED_MM_S, 1.0)
        vel = np.array([np.cos(h), np.sin(h)]) * speed
        self._last_state = CrowdState(xy[None], vel[None], np.array([h]),
                                      np.array([self._phase]), np.array([amp]))
        return self._last_state

    def pose(self, k: int, joints: np.ndarray, shapes: BodyShapes) -> np.ndarray:
        """Face and arm joints set for frame k (joints (1, J, 3) from body.pose); records the
        frame's truth."""
        t = k / FPS
        J = joints[0].copy()
        L = {n: float(v[0]) for n, v in shapes.lengths.items()}
        look = next((p for t0, t1, p in self.track.looks if t0 <= t < t1), None)
        if look is not None:
            _turn_head(J, look)
        truth = {"walking": False, "arm_moving": False, "pointing": None, "touch": None,
                 "gesture": None}
        for act in self.track.acts:
            if not act.t0 <= t < act.t1:
                continue
            u = t - act.t0
            if act.kind in ("point", "touch"):
                w = _smooth(u / RAISE_S) * _smooth((act.t1 - t) / RAISE_S)
                held = u >= RAISE_S and act.t1 - t >= RAISE_S
                truth["arm_moving"] = not held
                target = act.target
                if act.kind == "point":
                    tip_goal = None
                    err = self._aim_error(act)
                    goal = _arm_pointing(J, act.hand, target, err, L)
                else:
                    tip_goal = target
                    goal = _arm_reaching(J, act.hand, target, L)
                _blend_arm(J, act.hand, goal, w)
                side = ("LEFT", "RIGHT")[act.hand]
                if held:
                    hold_frame = int(round((u - RAISE_S) * FPS))
                    if act.kind == "point":
                        eye = (J[_I["EYE_LEFT"]] + J[_I["EYE_RIGHT"]]) / 2
                        d = J[_I[f"HANDTIP_{side}"]] - eye
                        hit = ray_hit(eye, d / np.linalg.norm(d))
                        truth["pointing"] = {
                            "hand": ("left", "right")[act.hand], "target_px": act.target_px,
                            "hit_px": None if hit is None else hit[0],
                            "hit_mm": None if hit is None else hit[1], "hold_frame": hold_frame}
                    else:
                        truth["touch"] = {"hand": ("left", "right")[act.hand],
                                          "px": display_px(tip_goal), "mm": tip_goal,
                                          "hold_frame": hold_frame}
            else:
                truth["gesture"] = act.kind
                _gesture(J, act, u, L)
        st = self._last_state
        truth["walking"] = bool(np.linalg.norm(st.velocity_mm_s[0]) > 100.0)
        eye = (J[_I["EYE_LEFT"]] + J[_I["EYE_RIGHT"]]) / 2
        d = J[_I["NOSE"]] - (J[_I["EAR_LEFT"]] + J[_I["EAR_RIGHT"]]) / 2
        hit = ray_hit(eye, d / np.linalg.norm(d))
        truth["head_px"] = None if hit is None else hit[0]
        truth["head_mm"] = None if hit is None else hit[1]
        truth["distance_mm"] = float(abs(WALL_Y - J[_I["PELVIS"]][1]))
        self.truth.append([truth])
        out = joints.copy()
        out[0] = J
        return out

    _last_state: CrowdState | None = None

    def write_truth(self, session_dir, timestamps_usec) -> dict:
        """truth/surfaces.json (the display, in the world) and truth/display.jsonl (per master
        frame: the person's pointing, touch, head-ray hit, distance, walking, arm movement)."""
        import orjson

        from kinfuse.io.output import Output
        from kinfuse.surfaces.model import fit_rectangle, write_surfaces

        out = Path(session_dir) / "truth"
        write_surfaces(out / "surfaces.json", {"display": fit_rectangle(
            "display", DISPLAY_CORNERS, list(DISPLAY_PIXELS))})
        with Output(out / "display.jsonl") as f:
            for t, frame in zip(timestamps_usec, self.truth, strict=True):
                f.write(orjson.dumps({"timestamp_usec": int(t), "person": 1, **frame[0]},
                                     option=orjson.OPT_SERIALIZE_NUMPY) + b"\n")
        return {"surfaces": "truth/surfaces.json", "display": "truth/display.jsonl"}

    def _aim_error(self, act: _Act) -> np.ndarray:
        if not hasattr(act, "err"):
            act.err = self.rng.normal(0.0, np.radians(AIM_ERROR_DEG), 2)
        return act.err + self.aim_bias


def _rot(axis, angle) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def _turn_head(J: np.ndarray, target) -> None:
    """Turn the face (nose, eyes, ears, head) about the neck so that the ears' midpoint ->
    nose direction, from the eyes, aims at target (two passes: the eyes move with it)."""
    neck = J[_I["NECK"]].copy()
    for _ in range(2):
        eye = (J[_I["EYE_LEFT"]] + J[_I["EYE_RIGHT"]]) / 2
        d0 = J[_I["NOSE"]] - (J[_I["EAR_LEFT"]] + J[_I["EAR_RIGHT"]]) / 2
        d0 /= np.linalg.norm(d0)
        d1 = np.asarray(target) - eye
        d1 /= np.linalg.norm(d1)
        axis = np.cross(d0, d1)
        s = np.linalg.norm(axis)
        if s < 1e-9:
            return
        R = _rot(axis, np.arctan2(s, d0 @ d1))
        J[FACE] = (J[FACE] - neck) @ R.T + neck


_CHAIN = ("SHOULDER", "ELBOW", "WRIST", "HAND", "HANDTIP")


def _chain(side: str) -> list[int]:
    return [_I[f"{n}_{side}"] for n in _CHAIN]


def _place_arm(S, tip, L, bend_dir) -> np.ndarray:
    """(5, 3) shoulder, elbow, wrist, hand, tip: elbow bent toward bend_dir, forearm and hand
    straight from the elbow to the tip (a pointing or reaching hand does not bend the wrist)."""
    a = L["upper_arm"]
    b = L["forearm"] + L["hand"] + L["handtip"]
    r = float(np.linalg.norm(tip - S))
    r = min(r, a + b - 1e-3)
    d = (tip - S) / np.linalg.norm(tip - S)
    cos_a = np.clip((a * a + r * r - b * b) / (2 * a * r), -1, 1)
    perp = bend_dir - (bend_dir @ d) * d
    perp /= max(np.linalg.norm(perp), 1e-9)
    elbow = S + a * (cos_a * d + np.sqrt(1 - cos_a**2) * perp)
    f = (tip - elbow) / np.linalg.norm(tip - elbow)
    wrist = elbow + L["forearm"] * f
    hand = wrist + L["hand"] * f
    return np.array([S, elbow, wrist, hand, hand + L["handtip"] * f])


def _down(J) -> np.ndarray:
    d = J[_I["PELVIS"]] - J[_I["NECK"]]
    return d / np.linalg.norm(d)


def _arm_pointing(J, hand, target, err, L) -> np.ndarray:
    """The arm pointing from the eyes at target, off by err (2 angles, rad): the fingertip on
    the eye-target ray, the arm nearly straight (elbow bent ~10 degrees)."""
    side = ("LEFT", "RIGHT")[hand]
    S = J[_I[f"SHOULDER_{side}"]]
    eye = (J[_I["EYE_LEFT"]] + J[_I["EYE_RIGHT"]]) / 2
    d = np.asarray(target) - eye
    d /= np.linalg.norm(d)
    down = _down(J)
    side_ax = np.cross(d, down)
    side_ax /= np.linalg.norm(side_ax)
    d = _rot(side_ax, err[0]) @ (_rot(down, err[1]) @ d)
    a, b = L["upper_arm"], L["forearm"] + L["hand"] + L["handtip"]
    reach = np.sqrt(a * a + b * b + 2 * a * b * np.cos(np.radians(10.0)))
    w = eye - S
    bq = d @ w
    s = -bq + np.sqrt(max(bq * bq - (w @ w - reach * reach), 0.0))
    tip = eye + s * d
    return _place_arm(S, tip, L, down)


def _arm_reaching(J, hand, point, L) -> np.ndarray:
    side = ("LEFT", "RIGHT")[hand]
    S = J[_I[f"SHOULDER_{side}"]]
    return _place_arm(S, np.asarray(point, float), L, _down(J))


def _blend_arm(J, hand, goal, w) -> None:
    idx = _chain(("LEFT", "RIGHT")[hand])
    J[idx] = (1 - w) * J[idx] + w * goal


def _gesture(J, act: _Act, u: float, L) -> None:
    """Gestures that are not pointing, shaped as people make them."""
    dur = act.t1 - act.t0
    w = _smooth(u / 0.4) * _smooth((dur - u) / 0.4)
    down = _down(J)
    up = -down
    left = J[_I["SHOULDER_LEFT"]] - J[_I["SHOULDER_RIGHT"]]
    left /= np.linalg.norm(left)
    fwd = np.cross(left, up)
    hands = [act.hand] if act.kind != "hips" else [0, 1]
    for hand in hands:
        side = ("LEFT", "RIGHT")[hand]
        sgn = 1.0 if hand == 0 else -1.0
        S = J[_I[f"SHOULDER_{side}"]]
        if act.kind == "wave":  # hand up beside the head, forearm swinging at 2 Hz
            elbow = S + L["upper_arm"] * (0.85 * sgn * left + 0.2 * fwd - 0.1 * up) / 0.88
            ang = np.radians(25.0) * np.sin(2 * np.pi * 2.0 * u)
            f = np.cos(ang) * up + np.sin(ang) * sgn * left
            tip = elbow + (L["forearm"] + L["hand"] + L["handtip"]) * f
            goal = _place_arm(S, tip, L, -up + sgn * left)
        elif act.kind == "scratch":  # fingertips on the side of the head, rubbing
            head = J[_I["HEAD"]]
            tip = head + 60.0 * sgn * left + 30.0 * up + 15.0 * np.sin(2 * np.pi * 3.0 * u) * fwd
            goal = _place_arm(S, tip, L, sgn * left + 0.3 * up)
        else:  # hands on the hips, elbows out
            hip = J[_I[f"HIP_{side}"]]
            tip = hip + 80.0 * sgn * left + 40.0 * up - 30.0 * fwd
            goal = _place_arm(S, tip, L, sgn * left - 0.5 * fwd)
        _blend_arm(J, hand, goal, w)

