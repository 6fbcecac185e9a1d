"""The `tracked` matcher: persistent people, each sensor's bodies assigned to them every frame.

Per sensor, bodies go to tracks by optimal assignment (Hungarian) on a multi-joint cost, the mean
distance over joints of the torso confident in both (the smaller of the body as reported and
mirrored, so a left/right swap does not break the match), gated. A (sensor, body_id) keeps the
track it was assigned before: the pair gets a bonus and a looser gate, and the association is
dropped only after several frames of disagreement (meanwhile the body is held out of the merge).
Bodies no track takes start a new, tentative track; it is reported once it has enough evidence
(sources x frames). Tracks seen by no sensor coast on their velocity for a while with a growing
gate, so a person hidden for a moment keeps their id. Two tracks that turn out to be one person
(close torsos, no sensor in common) are merged. A walking person whose fused skeleton keeps
facing backwards has its labelling turned around (the flip repair then follows it).
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

from kinfuse.fuse.flip import facing_xy
from kinfuse.fuse.world import Group, Observations
from kinfuse.skeleton import Confidence, JointSet

_BIG = 1e9


class Track:
    __slots__ = ("id", "born", "pos", "conf", "t", "seen_t", "vel", "evidence", "confirmed",
                 "alive", "facing_bad", "keys", "sensors")

    def __init__(self, born: int, t: int):
        self.id: int | None = None
        self.born = born
        self.pos: np.ndarray | None = None  # (J, 3) last fused skeleton
        self.conf: np.ndarray | None = None
        self.t = t  # time of pos
        self.seen_t = t
        self.vel = np.zeros(3)  # mm per usec
        self.evidence = 0
        self.confirmed = False
        self.alive = True
        self.facing_bad = 0
        self.keys: set = set()  # associations (sensor, body_id) pointing here
        self.sensors: frozenset = frozenset()  # sensor indices seen in the last frame

    def predict(self, t: int) -> np.ndarray:
        dt = min(t - self.t, 500_000)  # do not extrapolate a stopped walker across the room
        return self.pos + self.vel * dt


def torso_cost(pred: np.ndarray, pred_ok: np.ndarray, torso: np.ndarray, torso_m: np.ndarray,
               ok: np.ndarray) -> np.ndarray:
    """(T, N) mean distance between predicted torsos (T, K, 3) and bodies' torsos (N, K, 3),
    over joints confident in both, the smaller of the body as reported and mirrored."""
    w = pred_ok[:, None] & ok[None]  # (T, N, K)
    n = w.sum(-1)
    d = np.sqrt(((pred[:, None] - torso[None]) ** 2).sum(-1))
    dm = np.sqrt(((pred[:, None] - torso_m[None]) ** 2).sum(-1))
    c = np.minimum((d * w).sum(-1), (dm * w).sum(-1)) / np.maximum(n, 1)
    return np.where(n >= 2, c, _BIG)


class TrackedMatcher:
    name = "tracked"

    def __init__(self, joint_set: JointSet, n_sensors: int, isolated: str = "confirm",
                 gate_mm: float = 300.0, keep_gate_mm: float = 500.0, bonus_mm: float = 150.0,
                 confirm_evidence: int = 3, drop_after: int = 3, coast_usec: int = 1_000_000,
                 max_speed_mm_s: float = 1500.0, dup_gate_mm: float = 200.0, dup_frames: int = 3,
                 facing_check: bool = True):
        self.js = joint_set
        self.n_sensors = n_sensors
        self.isolated = isolated
        self.gate_mm = gate_mm
        self.keep_gate_mm = keep_gate_mm
        self.bonus_mm = bonus_mm
        self.confirm_evidence = 1 if isolated == "include" else confirm_evidence
        self.drop_after = drop_after
        self.coast_usec = coast_usec
        self.max_speed = max_speed_mm_s / 1e6
        self.dup_gate_mm = dup_gate_mm
        self.dup_frames = dup_frames
        self.facing_check = facing_check
        self.torso = joint_set.torso_indices
        self.torso_m = joint_set.mirror[self.torso]
        self.tracks: list[Track] = []
        self.assoc: dict[tuple[int, int], list] = {}  # (sensor, body_id) -> [track, disagree]
        self.next_id = 1
        self.frame = 0
        self.held = 0  # bodies held out of the merge while their association is in doubt
        self.dup: dict = {}  # (older, younger) tracks -> consecutive frames seen as one person

    # --- per frame ----------------------------------------------------------------------------

    def step(self, t: int, obs: Observations) -> list[Group]:
        self.frame += 1
        tracks = [tr for tr in self.tracks if tr.pos is not None]
        members: dict[Track, list[int]] = {}
        free: list[int] = []
        if obs.n:
            sensor = obs.sensor.tolist()
            body = obs.body_id.tolist()
            keys = list(zip(sensor, body, strict=True))
            if tracks:
                cost = self._cost(t, tracks, obs)
                gate = np.array([self.gate_mm + min(self.max_speed * (t - tr.seen_t), 1000.0)
                                 for tr in tracks])
                row_of = {tr: i for i, tr in enumerate(tracks)}
                bounds = np.searchsorted(obs.sensor, np.arange(self.n_sensors + 1)).tolist()
                for s in range(self.n_sensors):
                    lo, hi = bounds[s], bounds[s + 1]
                    if hi > lo:
                        self._assign_sensor(cost[:, lo:hi], gate, lo, keys, tracks, row_of,
                                            members, free)
            else:
                free = list(range(obs.n))
            for tr, m in self._births(t, obs, keys, free):
                members[tr] = m
        return self._groups(t, members)

    def _cost(self, t: int, tracks: list[Track], obs: Observations) -> np.ndarray:
        pred = np.stack([tr.pos[self.torso] + tr.vel * min(t - tr.t, 500_000) for tr in tracks])
        pred_ok = np.stack([tr.conf[self.torso] >= Confidence.LOW for tr in tracks])
        torso = obs.positions_mm[:, self.torso]
        torso_m = obs.positions_mm[:, self.torso_m]
        ok = obs.confidence[:, self.torso] >= Confidence.LOW
        return torso_cost(pred, pred_ok, torso, torso_m, ok)

    def _assign_sensor(self, C, gate, lo, keys, tracks, row_of, members, free):
        feasible = C <= gate[:, None]
        A = C.copy()
        known = []
        for j in range(C.shape[1]):
            a = self.assoc.get(keys[lo + j])
            if a is not None and a[0].alive and a[0] in row_of:
                r = row_of[a[0]]
                feasible[r, j] = C[r, j] <= self.keep_gate_mm + gate[r] - self.gate_mm
                A[r, j] -= self.bonus_mm
                known.append((j, a))
            else:
                known.append((j, None))
        A[~feasible] = _BIG
        rows, cols = linear_sum_assignment(A)
        got = {int(c): tracks[r] for r, c in zip(rows, cols, strict=True) if feasible[r, c]}
        for j, a in known:
            n = lo + j
            tr = got.get(j)
            if a is not None:
                if tr is a[0]:
                    a[1] = 0
                    members.setdefault(tr, []).append(n)
                    continue
                a[1] += 1
                if a[1] < self.drop_after:
                    self.held += 1
                    continue
                self._unlink(keys[n])
            elif keys[n] in self.assoc:
                self._unlink(keys[n])  # its track died
            if tr is None:
                free.append(n)
            else:
                self._link(keys[n], tr)
                members.setdefault(tr, []).append(n)

    def _link(self, key, tr: Track):
        self.assoc[key] = [tr, 0]
        tr.keys.add(key)

    def _unlink(self, key):
        a = self.assoc.pop(key, None)
        if a is not None:
            a[0].keys.discard(key)

    def _births(self, t: int, obs: Observations, keys, free: list[int]):
        """New tentative tracks from the bodies no track took, one per person across sensors."""
        clusters: list[list[int]] = []
        if not free:
            return []
        torso = obs.positions_mm[:, self.torso]
        torso_m = obs.positions_mm[:, self.torso_m]
        ok = obs.confidence[:, self.torso] >= Confidence.LOW
        for n in free:
            best, best_cost = None, self.gate_mm
            for c in clusters:
                if any(obs.sensor[m] == obs.sensor[n] for m in c):
                    continue
                first = c[0]
                cost = torso_cost(torso[first][None], ok[first][None], torso[n][None],
                                  torso_m[n][None], ok[n][None])[0, 0]
                if cost < best_cost:
                    best, best_cost = c, cost
            if best is None:
                clusters.append([n])
            else:
                best.append(n)
        born = []
        for c in clusters:
            tr = Track(self.frame, t)
            self.tracks.append(tr)
            for n in c:
                self._link(keys[n], tr)
            born.append((tr, c))
        return born

    def _groups(self, t: int, members: dict) -> list[Group]:
        groups = []
        for tr in self.tracks:
            m = members.get(tr)
            if m is None:
                continue
            tr.evidence += len(m)
            if not tr.confirmed and tr.evidence >= self.confirm_evidence:
                tr.confirmed = True
            if tr.confirmed and tr.id is None:
                tr.id = self.next_id
                self.next_id += 1
            output = tr.confirmed and not (self.isolated == "drop" and len(m) == 1)
            groups.append(Group(tr, m, tr.id, output))
        return groups

    def references(self, t: int, groups: list[Group]):
        """(P, J, 3) predicted skeletons of the groups' tracks and a (P,) mask of which exist."""
        J = self.js.n_joints
        ref = np.zeros((len(groups), J, 3))
        has = np.zeros(len(groups), bool)
        for i, g in enumerate(groups):
            if g.person.pos is not None:
                ref[i] = g.person.predict(t)
                has[i] = True
        return ref, has

    def update(self, t: int, groups: list[Group], obs: Observations, pos: np.ndarray,
               conf: np.ndarray) -> None:
        """Take the fused skeletons into the tracks; end the tracks nobody saw for too long."""
        pelvis = self.js.pelvis_index
        for i, g in enumerate(groups):
            tr = g.person
            if tr.pos is not None and t > tr.t:
                v = (pos[i, pelvis] - tr.pos[pelvis]) / (t - tr.t)
                tr.vel = 0.7 * tr.vel + 0.3 * v
                speed = np.linalg.norm(tr.vel)
                if speed > 3 * self.max_speed:
                    tr.vel *= 3 * self.max_speed / speed
            tr.pos = pos[i]
            tr.conf = conf[i]
            tr.t = tr.seen_t = t
            tr.sensors = frozenset(obs.sensor[g.members].tolist())
        if self.facing_check and groups:
            self._check_facing(groups, pos)
        seen = {g.person for g in groups}
        for tr in self.tracks:
            if tr in seen:
                continue
            if not tr.confirmed or t - tr.seen_t > self.coast_usec:
                tr.alive = False
        self._merge_duplicates(groups, pos)
        dead = [tr for tr in self.tracks if not tr.alive]
        if dead:
            for tr in dead:
                for key in list(tr.keys):
                    self._unlink(key)
            self.tracks = [tr for tr in self.tracks if tr.alive]

    def _check_facing(self, groups: list[Group], pos: np.ndarray):
        vel = np.stack([g.person.vel[:2] for g in groups]) * 1e6  # mm/s
        speed = np.linalg.norm(vel, axis=1)
        moving = speed > 400.0
        if not moving.any():
            return
        dot = (facing_xy(pos, self.js) * vel).sum(1) / np.maximum(speed, 1e-9)
        for i in np.nonzero(moving)[0]:
            tr = groups[i].person
            tr.facing_bad = tr.facing_bad + 1 if dot[i] < -0.5 else 0
            if tr.facing_bad >= 15:
                # The whole track has been labelled mirrored: turn its reference around.
                m = self.js.mirror
                tr.pos, tr.conf = tr.pos[m], tr.conf[m]
                tr.facing_bad = 0

    def _merge_duplicates(self, groups: list[Group], pos: np.ndarray):
        if len(groups) < 2:
            self.dup = {}
            return
        torso = pos[:, self.torso]
        d = np.sqrt(((torso[:, None] - torso[None]) ** 2).sum(-1)).mean(-1)
        close = np.argwhere(np.triu(d < self.dup_gate_mm, 1))
        counts = {}
        for i, j in close.tolist():
            a, b = groups[i].person, groups[j].person
            if not (a.alive and b.alive) or (a.sensors & b.sensors):
                continue
            old, young = (a, b) if (a.confirmed, -a.born) >= (b.confirmed, -b.born) else (b, a)
            n = counts[old, young] = self.dup.get((old, young), 0) + 1
            if n >= self.dup_frames or not young.confirmed:
                for key in list(young.keys):
                    self._link(key, old)
                young.keys.clear()
                young.alive = False
                old.evidence += young.evidence
        self.dup = counts
