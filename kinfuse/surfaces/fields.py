"""Per fused body and frame: pointing, looking, touching, distance_mm and zone (docs/surfaces.md),
and the events they imply. One `SurfaceFields` per run keeps every person's state by id.

Rays (the literature's names):
- pointing: the eye-fingertip ray, from the eyes' midpoint through the fingertip. The fingertip
  is the HANDTIP joint moved onto the line through elbow, wrist, hand and tip: a pointing
  forearm and hand are straight (the wrist is not bent when people point across a room), and
  the tip, the noisiest joint the tracker reports, then borrows the steadier joints' line.
  Fallbacks, in the confidence: the HAND joint when the tip is not tracked (0.7), the forearm's
  own direction from the wrist when the hand is not either (0.4); LOW joints (occluded,
  guessed) halve it, and a missing eye pair uses HEAD (x0.7).
- looking: from the eyes' midpoint along the direction from the ears' midpoint through the nose
  (HEAD to NOSE tilts up by about 15 degrees: the head joint sits above the ears).
- touching: a fingertip within TOUCH_START_MM of a surface's plane (inside it too: a tracked
  fingertip reads a little behind a wall it touches), over the rectangle.
- distance_mm: the pelvis's unsigned distance to each surface's plane; zone: Hall's proxemic
  zones of that distance, with a HYSTERESIS_MM band so that standing on a border does not flip.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from kinfuse.errors import UsageError
from kinfuse.skeleton import JointSet
from kinfuse.surfaces.events import event
from kinfuse.surfaces.geometry import Planes
from kinfuse.surfaces.gestures import WINDOW, ArmFeatures, HandState, PointingRules
from kinfuse.surfaces.model import Surface
from kinfuse.surfaces.smoothing import OneEuro

HALL_MM = (450.0, 1200.0, 3600.0)  # Hall (1966): intimate / personal / social / public
ZONES = ("intimate", "personal", "social", "public")
HYSTERESIS_MM = 50.0
TOUCH_START_MM = 50.0
TOUCH_KEEP_MM = 80.0
TOUCH_MARGIN_MM = 30.0  # beyond the rectangle's edge, still on it (the bezel)
TOUCH_START_FRAMES = 2
TOUCH_END_FRAMES = 3
TOUCH_MEAN_FRAMES = 30
LEAVE_USEC = 500_000  # an id unseen this long has left (fused ids blink for a frame or two)
DWELL_MIN_S = 1.0
DWELL_END_FRAMES = 5  # frames the gaze must be elsewhere for a dwell to end
DWELL_GRID = (3, 3)
HANDS = ("left", "right")
_TIP_WEIGHTS = np.array([1 / 1.8**2, 1 / 2.4**2, 1 / 3.0**2, 1 / 4.0**2])  # elbow..tip:
# the farther down the arm, the noisier a tracker's joint (k4abt's tip and hand scatter most)
_NEEDED = ("PELVIS", "NECK", "HEAD", "NOSE", "EYE_LEFT", "EYE_RIGHT", "EAR_LEFT", "EAR_RIGHT",
           "SHOULDER_LEFT", "ELBOW_LEFT", "WRIST_LEFT", "HAND_LEFT", "HANDTIP_LEFT",
           "SHOULDER_RIGHT", "ELBOW_RIGHT", "WRIST_RIGHT", "HAND_RIGHT", "HANDTIP_RIGHT")


@dataclass(frozen=True)
class FieldOptions:
    zones_mm: tuple[float, float, float] = HALL_MM
    smoothing: str = "live"  # live: causal 1-euro; none: raw per frame (the baseline)
    rules: PointingRules = field(default_factory=PointingRules)
    dwell_grid: tuple[int, int] = DWELL_GRID
    dwell_min_s: float = DWELL_MIN_S
    # 1-euro tuning as Casiez et al. prescribe: the cutoff at rest for a still pointer's jitter,
    # then beta for a moving one's lag (benchmarks/bench_surfaces.py measures both)
    min_cutoff_hz: float = 0.5
    beta: float = 0.01
    pointing_offset_deg: tuple[float, float] | None = None  # (pitch, yaw) taken off the rays

    def check(self) -> FieldOptions:
        z = self.zones_mm
        if len(z) != 3 or not all(np.isfinite(z)) or not 0 < z[0] < z[1] < z[2] <= 1e6:
            raise UsageError(f"--zones must be three increasing distances in mm, got {list(z)}")
        if self.smoothing not in ("live", "none"):
            raise UsageError(f"unknown smoothing {self.smoothing!r}")
        return self


_W_SUM = float(_TIP_WEIGHTS.sum())


def _norms(v: np.ndarray) -> np.ndarray:
    return np.sqrt(np.einsum("...k,...k->...", v, v))


def straight_tips(e, w, h, t) -> np.ndarray:
    """(R, 3) fingertips moved onto the weighted line through elbow, wrist, hand and tip (its
    principal axis, by two power steps from the elbow-tip direction: the points lie close to a
    line, so the first step already lands within a fraction of a degree)."""
    pts = np.stack([e, w, h, t], axis=1)  # (R, 4, 3)
    c = np.einsum("k,rkd->rd", _TIP_WEIGHTS, pts) / _W_SUM
    d = pts - c[:, None]
    cov = np.einsum("k,rki,rkj->rij", _TIP_WEIGHTS, d, d)
    axis = t - e
    for _ in range(2):
        axis = np.einsum("rij,rj->ri", cov, axis)
        axis = axis / np.maximum(_norms(axis), 1e-12)[:, None]
    out = c + np.einsum("rd,rd->r", t - c, axis)[:, None] * axis
    return np.where(np.isfinite(out), out, t)


class _Person:
    def __init__(self, pid: int, t: int, opts: FieldOptions, n_surfaces: int):
        self.pid = pid
        self.first = self.last = t
        self.hands = [HandState(opts.rules), HandState(opts.rules)]
        self.touch = [None, None]  # per hand: (surface index, px) while touching
        self.touch_run = [0, 0]
        self.touch_pts = [[], []]  # the in-plane points of the touch so far
        self.filter = OneEuro(opts.min_cutoff_hz, opts.beta)
        self.pointing_hand: int | None = None
        self.episode: list = []  # (surface index, px) per frame of the pointing episode
        self.episode_start = t
        self.zone = [None] * n_surfaces
        self.dwell = None  # [surface, cell, start_usec, last_usec, misses]


class SurfaceFields:
    """Fields and events of fused frames, frame after frame (`step`), for one run."""

    def __init__(self, surfaces: dict[str, Surface], joint_set_: JointSet,
                 options: FieldOptions | None = None):
        self.opts = (options or FieldOptions()).check()
        missing = [n for n in _NEEDED if n not in joint_set_.joint_names]
        if missing:
            raise UsageError(f"--surfaces needs the face and hand joints of k4abt32; joint set "
                             f"{joint_set_.name} lacks {', '.join(missing[:4])}")
        self.surfaces = surfaces
        self.planes = Planes.of(surfaces)
        self.ids = self.planes.ids
        self.j = {n: joint_set_.index(n) for n in _NEEDED}
        self.people: dict[int, _Person] = {}
        self.in_front = 0  # person-frames with the pelvis in front of some surface
        self.person_frames = 0
        self._new_filters: dict[int, OneEuro] = {}
        self._tip_history: dict[int, np.ndarray] = {}

    # -- one frame -----------------------------------------------------------------------------

    def step(self, t: int, ids, positions_mm, confidence) -> tuple[list[dict], list[dict]]:
        """One frame: (per body its fields, in the frame's order; the events it decided)."""
        return self.steps([(t, ids, positions_mm, confidence)])[0]

    def steps(self, frames) -> list[tuple[list[dict], list[dict]]]:
        """Frames (t, ids, positions (P, J, 3), confidences (P, J)) in time order, worked out
        together: the geometry of every body of every frame in array calls, then each body's
        state machines frame after frame. The same result as one step() per frame."""
        rows = [(t, pid, pos[i], conf[i]) for t, ids, pos, conf in frames
                for i, pid in enumerate(np.asarray(ids).tolist())]
        g = self._geometry(rows) if rows else None
        results = []
        r = 0
        for t, ids, _, _ in frames:
            events: list[dict] = []
            out = []
            seen = set()
            for pid in np.asarray(ids).tolist():
                seen.add(pid)
                p = self.people.get(pid)
                if p is None:
                    p = self.people[pid] = _Person(pid, t, self.opts, len(self.planes))
                    events.append(event("person_entered", t, pid))
                p.last = t
                out.append(self._body(t, p, g, r, events))
                r += 1
            for pid in [q for q, p in self.people.items()
                        if q not in seen and t - p.last > LEAVE_USEC]:
                p = self.people.pop(pid)
                self._tip_history.pop(pid, None)
                self._close(p, p.last, events)
                for k, z in enumerate(p.zone):
                    if z is not None:
                        events.append(event("zone_left", t, pid, surface=self.ids[k],
                                            zone=ZONES[z]))
                events.append(event("person_left", t, pid, last_seen_usec=int(p.last)))
            results.append((out, events))
        return results

    def finish(self, t: int | None) -> list[dict]:
        """Episodes still open at the end of the stream (pointing, dwell) closed at t."""
        events: list[dict] = []
        for p in self.people.values():
            self._close(p, p.last if t is None else t, events)
        return events

    # -- the geometry of many bodies at once -----------------------------------------------------

    def _geometry(self, rows) -> dict:
        j = self.j
        R = len(rows)
        pos = np.array([r[2] for r in rows], float)  # (R, J, 3)
        conf = np.array([r[3] for r in rows])  # (R, J)
        w = np.where(conf <= 0, 0.0, np.where(conf == 1, 0.5, 1.0))  # confidence factors
        P = {n: pos[:, i] for n, i in j.items()}
        W = {n: w[:, i] for n, i in j.items()}
        g: dict = {}
        pelvis = P["PELVIS"]
        dist = self.planes.signed_distance(pelvis)  # (R, S)
        g["dist"] = dist
        g["front"] = ((dist > 0) & self.planes.inside(self.planes.plane_mm(pelvis), 1e4)).any(1)
        # eyes: both, one, else the head
        both = (W["EYE_LEFT"] > 0) & (W["EYE_RIGHT"] > 0)
        one_l = W["EYE_LEFT"] > 0
        eye = np.where(both[:, None], (P["EYE_LEFT"] + P["EYE_RIGHT"]) / 2,
                       np.where(one_l[:, None], P["EYE_LEFT"],
                                np.where((W["EYE_RIGHT"] > 0)[:, None], P["EYE_RIGHT"],
                                         P["HEAD"])))
        g["eye_q"] = np.where(both, np.minimum(W["EYE_LEFT"], W["EYE_RIGHT"]),
                              np.where(one_l | (W["EYE_RIGHT"] > 0),
                                       0.5 * np.maximum(W["EYE_LEFT"], W["EYE_RIGHT"]),
                                       0.7 * W["HEAD"]))
        up = P["NECK"] - pelvis
        n_up = np.linalg.norm(up, axis=1)
        g["up_ok"] = n_up > 1e-6
        up = up / np.maximum(n_up, 1e-9)[:, None]
        ext = np.zeros((R, 2))
        raised = np.zeros((R, 2))
        mode = np.full((R, 2), -1)  # 0 eye-fingertip, 1 eye-hand, 2 forearm, -1 not tracked
        q = np.zeros((R, 2))
        tips = np.full((R, 2, 3), np.nan)
        wrists = np.full((R, 2, 3), np.nan)
        elbows = np.full((R, 2, 3), np.nan)
        for k, side in enumerate(("LEFT", "RIGHT")):
            S, E, Wr, H, T = (P[f"{n}_{side}"] for n in ("SHOULDER", "ELBOW", "WRIST", "HAND",
                                                          "HANDTIP"))
            cS, cE, cW, cH, cT = (W[f"{n}_{side}"] for n in ("SHOULDER", "ELBOW", "WRIST",
                                                              "HAND", "HANDTIP"))
            arm = (cS > 0) & (cE > 0) & (cW > 0)
            m = np.where(~arm, -1, np.where((cT > 0) & (cH > 0), 0, np.where(cH > 0, 1, 2)))
            est = np.where((m == 0)[:, None], straight_tips(E, Wr, H, T),
                           np.where((m == 1)[:, None], H, Wr))
            hand = np.where((m == 2)[:, None], Wr, H)
            chain = (_norms(E - S) + _norms(Wr - E) + _norms(hand - Wr) + _norms(est - hand))
            reach_v = est - S
            reach = _norms(reach_v)
            ext[:, k] = reach / np.maximum(chain, 1e-6)
            cos_down = -np.einsum("ij,ij->i", reach_v, up) / np.maximum(reach, 1e-6)
            raised[:, k] = np.degrees(np.arccos(np.clip(cos_down, -1.0, 1.0)))
            q[:, k] = np.select([m == 0, m == 1, m == 2],
                                [np.minimum.reduce([cT, cH, cE, cW]),
                                 0.7 * np.minimum(cH, cW), 0.4 * np.minimum(cE, cW)], 0.0)
            mode[:, k] = m
            tips[:, k] = np.where((m >= 0)[:, None], est, np.nan)
            wrists[:, k] = np.where(arm[:, None], Wr, np.nan)
            elbows[:, k] = np.where(arm[:, None], E, np.nan)
        g.update(ext=ext, raised=raised, mode=mode, q=q)
        face_ok = (W["NOSE"] > 0) & (W["EAR_LEFT"] > 0) & (W["EAR_RIGHT"] > 0)
        g["face_ok"] = face_ok
        raw = np.concatenate([eye[:, None], P["NOSE"][:, None],
                              ((P["EAR_LEFT"] + P["EAR_RIGHT"]) / 2)[:, None], tips, wrists,
                              elbows], axis=1)  # (R, 9, 3)
        # the causal 1-euro filter, each person's rows in time order
        if self.opts.smoothing == "live":
            sm = np.empty_like(raw)
            for r, row in enumerate(rows):
                p = self.people.get(row[1])
                f = p.filter if p is not None else self._pending_filter(row[1])
                sm[r] = f(row[0], raw[r])
        else:
            sm = raw
        g["spread"] = self._spreads(rows, tips)
        # every ray in one cast: pointing from the eyes (or the wrist) per hand, looking
        eye_s = sm[:, 0]
        origin = np.where((mode == 2)[..., None], sm[:, 5:7], eye_s[:, None])
        target = np.where((mode == 2)[..., None], 2 * sm[:, 5:7] - sm[:, 7:9], sm[:, 3:5])
        d_point = target - origin
        if self.opts.pointing_offset_deg is not None and len(self.planes):
            from kinfuse.surfaces.offset import correct, surfaces_up

            n_p = np.linalg.norm(d_point, axis=-1, keepdims=True)
            d_point = correct(d_point / np.where(n_p > 0, n_p, 1.0), surfaces_up(self.surfaces),
                              *self.opts.pointing_offset_deg)
        d_look = sm[:, 1] - sm[:, 2]
        origins = np.concatenate([origin[:, 0], origin[:, 1], eye_s])
        dirs = np.concatenate([d_point[:, 0], d_point[:, 1], d_look])
        n = np.linalg.norm(dirs, axis=1)
        ok = np.isfinite(n) & (n > 1e-9)
        dirs = np.where(ok[:, None], dirs / np.where(ok, n, 1.0)[:, None], np.nan)
        idx, mm, _, _, _ = self.planes.cast(np.nan_to_num(origins), np.nan_to_num(dirs))
        idx = np.where(ok, idx, -1)
        px = np.zeros_like(mm)
        hit = idx >= 0
        if hit.any():
            px[hit] = self.planes.to_px(idx[hit], mm[hit])
        g["ray_o"] = np.stack([origins[:R], origins[R:2 * R]], axis=1)
        g["ray_d"] = np.stack([dirs[:R], dirs[R:2 * R]], axis=1)
        g["ray_idx"] = np.stack([idx[:R], idx[R:2 * R]], axis=1)
        g["ray_mm"] = np.stack([mm[:R], mm[R:2 * R]], axis=1)
        g["ray_px"] = np.stack([px[:R], px[R:2 * R]], axis=1)
        g["look_idx"], g["look_px"] = np.where(face_ok, idx[2 * R:], -1), px[2 * R:]
        # touching candidates: each smoothed fingertip against every plane
        tip_s = sm[:, 3:5]  # (R, 2, 3)
        td = self.planes.signed_distance(tip_s)  # (R, 2, S)
        tmm = self.planes.plane_mm(tip_s)  # (R, 2, S, 2)
        g["touch_d"] = np.where(np.isfinite(td), np.abs(td), np.inf)
        g["touch_in"] = self.planes.inside(tmm, TOUCH_MARGIN_MM)
        g["touch_px"] = np.clip(tmm, 0, self.planes.size_mm) * self.planes.px_per_mm
        return g

    def _pending_filter(self, pid):
        """The filter of a person first seen in this batch (made before its _Person)."""
        f = self._new_filters.get(pid)
        if f is None:
            f = self._new_filters[pid] = OneEuro(self.opts.min_cutoff_hz, self.opts.beta)
        return f

    def _spreads(self, rows, tips) -> np.ndarray:
        """(R, 2) RMS spread of each fingertip over its last WINDOW frames (inf before)."""
        out = np.full((len(rows), 2), np.inf)
        by_id: dict[int, list[int]] = {}
        for r, row in enumerate(rows):
            by_id.setdefault(row[1], []).append(r)
        for pid, rs in by_id.items():
            hist = self._tip_history.get(pid)
            seq = tips[rs] if hist is None else np.concatenate([hist, tips[rs]])
            n_hist = 0 if hist is None else len(hist)
            if len(seq) >= WINDOW:
                win = np.lib.stride_tricks.sliding_window_view(seq, WINDOW, axis=0)
                # win: (N - WINDOW + 1, 2, 3, WINDOW)
                dev = win - win.mean(axis=-1, keepdims=True)
                spread = np.sqrt((dev ** 2).sum(axis=2).mean(axis=-1))  # (N', 2)
                ends = np.arange(WINDOW - 1, len(seq))  # the row each window ends on
                keep = ends >= n_hist
                out[np.array(rs)[ends[keep] - n_hist]] = spread[keep]
            self._tip_history[pid] = seq[-(WINDOW - 1):]
        return np.where(np.isfinite(out), out, np.inf)

    # -- one body, one frame: the state machines -------------------------------------------------

    def _body(self, t, p: _Person, g: dict, r: int, events) -> dict:
        if p.pid in self._new_filters:
            p.filter = self._new_filters.pop(p.pid)
        self.person_frames += 1
        self.in_front += bool(g["front"][r])
        dist = g["dist"][r]
        distance = {sid: round(abs(d), 1) for sid, d in zip(self.ids, dist.tolist(), strict=True)}
        zone = self._zones(t, p, np.abs(dist), events)
        touching = self._touching(t, p, g, r, events)
        pointing = self._pointing(t, p, g, r, touching, events)
        looking = None
        k = int(g["look_idx"][r])
        if k >= 0:
            px = g["look_px"][r]
            looking = {"surface": self.ids[k], "px": _r(px)}
            self._dwell(t, p, k, px, events)
        else:
            self._dwell(t, p, None, None, events)
        return {"pointing": pointing, "looking": looking, "touching": touching,
                "distance_mm": distance, "zone": zone}

    # -- pointing ----------------------------------------------------------------------------

    def _pointing(self, t, p: _Person, g, r, touching, events):
        active = []
        for k in (0, 1):
            hs = p.hands[k]
            if g["mode"][r, k] < 0 or not g["up_ok"][r]:
                hs.step(None)
                continue
            f = ArmFeatures(float(g["ext"][r, k]), float(g["raised"][r, k]),
                            float(g["spread"][r, k]))
            if hs.step(f, p.touch[k] is not None):
                active.append((k, f.extension))
        if not active:
            if p.pointing_hand is not None:
                self._end_pointing(t, p, events)
            return None
        hands = [k for k, _ in active]
        hand = p.pointing_hand if p.pointing_hand in hands else max(active, key=lambda x: x[1])[0]
        if p.pointing_hand is not None and hand != p.pointing_hand:
            self._end_pointing(t, p, events)
        d = g["ray_d"][r, hand]
        if not np.isfinite(d).all():
            return None
        q = float(g["q"][r, hand] * g["eye_q"][r])
        k = int(g["ray_idx"][r, hand])
        sid = px = mmv = None
        if k >= 0:
            sid, mmv, px = self.ids[k], g["ray_mm"][r, hand], g["ray_px"][r, hand]
        if p.pointing_hand is None:
            p.pointing_hand, p.episode, p.episode_start = hand, [], t
            events.append(event("pointing_start", t, p.pid, surface=sid, hand=HANDS[hand],
                                px=None if px is None else _r(px)))
        p.episode.append((k, px))
        return {"surface": sid, "hand": HANDS[hand], "px": None if px is None else _r(px),
                "mm": None if mmv is None else _r(mmv),
                "ray": {"origin": _r(g["ray_o"][r, hand]),
                        "direction": [round(x, 5) for x in d.tolist()]},
                "confidence": round(q, 2)}

    def _end_pointing(self, t, p: _Person, events) -> None:
        hits = [(k, px) for k, px in p.episode if k >= 0]
        fields = {"surface": None, "hand": HANDS[p.pointing_hand], "px": None,
                  "spread_px": None}
        if hits:
            ks = np.array([k for k, _ in hits])
            best = int(np.bincount(ks).argmax())
            pts = np.array([px for k, px in hits if k == best])
            med = np.median(pts, axis=0)
            fields = {"surface": self.ids[best], "hand": HANDS[p.pointing_hand], "px": _r(med),
                      "spread_px": _r(np.median(np.abs(pts - med), axis=0))}
        events.append(event("pointing_end", t, p.pid, **fields,
                            seconds=round((t - p.episode_start) / 1e6, 3)))
        p.pointing_hand, p.episode = None, []

    # -- touching ----------------------------------------------------------------------------

    def _touching(self, t, p: _Person, g, r, events):
        if not len(self.planes):
            return None
        result = None
        for k in (0, 1):
            cand = None
            if g["mode"][r, k] >= 0:
                d = g["touch_d"][r, k]
                near = d <= (TOUCH_KEEP_MM if p.touch[k] is not None else TOUCH_START_MM)
                on = near & g["touch_in"][r, k]
                if on.any():
                    s = int(np.argmin(np.where(on, d, np.inf)))
                    cand = (s, g["touch_px"][r, k, s])
            now = p.touch[k]
            if (cand is None) != (now is None):
                p.touch_run[k] += 1
                if p.touch_run[k] >= (TOUCH_START_FRAMES if cand is not None
                                      else TOUCH_END_FRAMES):
                    p.touch[k], p.touch_run[k] = cand, 0
                    p.touch_pts[k] = [] if cand is None else [cand[1]]
                    if cand is not None:
                        events.append(event("touch", t, p.pid, surface=self.ids[cand[0]],
                                            hand=HANDS[k], px=_r(cand[1])))
            else:
                p.touch_run[k] = 0
                if cand is not None:
                    if cand[0] != now[0]:
                        p.touch_pts[k] = []
                    p.touch[k] = cand
                    p.touch_pts[k] = (p.touch_pts[k] + [cand[1]])[-TOUCH_MEAN_FRAMES:]
            if p.touch[k] is not None and result is None:
                s = p.touch[k][0]
                # a touching fingertip is held still: the mean of its last frames on the surface
                px = np.mean(p.touch_pts[k], axis=0) if p.touch_pts[k] else p.touch[k][1]
                result = {"surface": self.ids[s], "hand": HANDS[k], "px": _r(px)}
        return result

    # -- zones and dwell -----------------------------------------------------------------------

    def _zones(self, t, p: _Person, dist, events) -> dict:
        edges = np.array(self.opts.zones_mm)
        out = {}
        for k, d in enumerate(dist.tolist()):
            z = p.zone[k]
            new = int(np.searchsorted(edges, d))
            if z is not None and new != z:  # cross a border by the band before it counts
                lo = edges[z - 1] if z > 0 else -np.inf
                hi = edges[z] if z < len(edges) else np.inf
                if lo - HYSTERESIS_MM <= d <= hi + HYSTERESIS_MM:
                    new = z
            if new != z:
                if z is not None:
                    events.append(event("zone_left", t, p.pid, surface=self.ids[k],
                                        zone=ZONES[z]))
                events.append(event("zone_entered", t, p.pid, surface=self.ids[k],
                                    zone=ZONES[new]))
                p.zone[k] = new
            out[self.ids[k]] = ZONES[p.zone[k]]
        return out

    def _cell(self, s: int, px) -> list[int]:
        cols, rows = self.opts.dwell_grid
        w, h = self.surfaces[self.ids[s]].pixels
        return [int(min(max(px[0] / w * cols, 0), cols - 1)),
                int(min(max(px[1] / h * rows, 0), rows - 1))]

    def _dwell(self, t, p: _Person, s, px, events) -> None:
        cell = None if s is None else (s, tuple(self._cell(s, px)))
        d = p.dwell
        if d is not None and cell == (d[0], d[1]):
            d[3], d[4] = t, 0
            return
        if d is not None:
            d[4] += 1
            if d[4] < DWELL_END_FRAMES:
                return
            self._end_dwell(p, t, events)
        if cell is not None:
            p.dwell = [cell[0], cell[1], t, t, 0]

    def _end_dwell(self, p: _Person, t, events) -> None:
        """A dwell ends when decided (t: events stay in time order); it lasted to `last`."""
        s, cell, start, last, _ = p.dwell
        p.dwell = None
        seconds = (last - start) / 1e6
        if seconds >= self.opts.dwell_min_s:
            events.append(event("dwell", t, p.pid, surface=self.ids[s], region=list(cell),
                                seconds=round(seconds, 3)))

    def _close(self, p: _Person, t, events) -> None:
        if p.pointing_hand is not None:
            self._end_pointing(t, p, events)
        if p.dwell is not None:
            self._end_dwell(p, t, events)

    def warnings(self) -> list[str]:
        if self.person_frames and not self.in_front:
            return [f"--surfaces: nobody was ever in front of any surface ({self.person_frames} "
                    "person-frames): is the surfaces file in the world of these extrinsics?"]
        return []


def _r(a) -> list[float]:
    return np.round(a, 1).tolist()
