"""The `tracked` matcher: persistent people, each sensor's bodies assigned to them every frame.

Per sensor, bodies go to tracks by optimal assignment (Hungarian) on a multi-joint cost, the mean
distance over the torso joints confident in both (the smaller of the body as reported and
mirrored, so a left/right swap does not break the match), gated. A (sensor, body_id) keeps the
track it was assigned before: the pair gets a bonus and a looser gate, and the association is
dropped only after several frames of disagreement (meanwhile the body is held out of the merge).

People nobody took are grouped across sensors and offered to the tracks nobody has seen for a
while (hidden behind others, out of range) in one optimal assignment over lost tracks and
"a newcomer": the cost of a lost track is -log of the density of where it would be now (a short
constant-velocity step from where it was last seen, spreading with the time hidden) plus a
log-likelihood ratio of body proportions (kinfuse.fuse.reid: bone lengths learnt while the
person was tracked); a newcomer costs `birth_cost`. A person too close to call (within
`revive_margin` of the next option) waits up to `pending_frames` frames, not shown, gathering
evidence; then they take a lost track's id or become a new, tentative track, reported once it
has enough evidence (sources x frames). Two tracks that turn out to be one person (close torsos,
no sensor in common) are merged.

Left/right (kinfuse.fuse.sides; nothing assumes a world axis: "up" is the extrinsics' or the
people's, kinfuse.fuse.up): the flip repair follows each track's labelling (history); a body
whose face points against its labelled torso is relabelled whatever the track says, and a track
whose fused face keeps doing so is turned around (revised whenever the evidence changes); with
sensor poses (`sensor_to_world`), a labelling that would make a body the mirror image whose
track's labelling began facing away from its sensor is impossible (a tracker's mirror image is
born facing its sensor, and then turns with the person, so facing away later proves nothing:
kinfuse.fuse.segments), which is how sensors on different sides of a person settle it. A fused face is evidence only while none of the
group's bodies was relabelled (a mirrored body's face is on its camera's side). Walking
direction is weak evidence (people step back): it turns a track only after checks in a row and
where the fused face clearly disagrees with the labelled torso too (the paper matcher's facing
check, kinfuse.fuse.flip.FacingCheck). A body of a known person is relabelled by its face only
after `face_frames` frames in a row (face joints are small and often occluded, yet MEDIUM).

A newcomer's labelling is often a guess (two sensors on opposite sides report mirror images of
each other; one sensor alone, facing it, may be a mirror image). Each track remembers since when
its labelling has been a guess (`Track.guess_since`: birth, revival, or the last evidence that
pinned or turned it); when evidence turns it, the stretch since then is reported as a
`Revision` (kinfuse.fuse.lookahead), which file output applies to the frames it still holds.

Track state lives in arrays (positions (T, J, 3), velocities, times, descriptors) so a frame
costs a few vectorised numpy operations whatever the number of people; Track objects only hold
the bookkeeping.
"""

from __future__ import annotations

import logging

import numpy as np

from kinfuse.fuse.assign import feasible_assignment, linear_sum_assignment
from kinfuse.fuse.flip import FacingCheck, face_flips, mirror_model
from kinfuse.fuse.lookahead import Revision
from kinfuse.fuse.reid import BoneLengths, DescriptorBank
from kinfuse.fuse.segments import LabelSegments
from kinfuse.fuse.sides import face_torso_cos, facing_sensor_cos
from kinfuse.fuse.up import UpDirection
from kinfuse.fuse.world import Group, Observations
from kinfuse.skeleton import Confidence, JointSet

_log = logging.getLogger(__name__)  # -v: tracks born, ended, re-identified, turned
_BIG = 1e9
_MAX_EXTRAPOLATION_USEC = 500_000  # do not carry a stopped walker across the room
_MAX_SPEED = 3e-3  # mm per usec (3 m/s): velocities beyond are noise
_WALKING = 5e-4  # mm per usec (0.5 m/s): faster, and for long enough, someone is walking
# Walking covers ground: at 1-1.5 m/s a gait cycle (two steps, about 1 s) is a stride of about
# 1.2-1.5 m, and a walk goes on stride after stride the same way; a step back or a lunge
# (0.4-0.6 m/s, issue 10) is one step of well under a metre, out and back within a second or
# two. Only someone who has kept going one way faster than _WALKING for a stride is walking.
_STRIDE_MM = 1200.0
_SAME_WAY_COS = 0.7  # frame to frame, a walker's velocity turns less than 45 degrees
_LOW = int(Confidence.LOW)
# Frames a body's relabelling is remembered while it belongs to no track (held out of the merge
# while its association is in doubt, then given to another or a new track): an id swap's
# aftermath lasts a few frames (drop_after), well under a second.
_CARRY = 30
_ONES3 = np.ones(3)
_sum = np.add.reduce  # what .sum() runs, without its Python wrapper


class Track:
    __slots__ = ("row", "id", "born", "evidence", "confirmed", "alive", "keys", "pending",
                 "appeared", "unsure", "votes", "known", "guess_since")

    def __init__(self, born: int):
        self.row = -1  # index into the matcher's arrays once it has a fused skeleton
        self.id: int | None = None
        self.born = born
        self.evidence = 0
        self.confirmed = False
        self.alive = True
        self.keys: set = set()  # associations (sensor, body_id) pointing here
        self.pending = 0  # frames left to decide whether this is a newcomer or someone lost
        self.appeared = None  # pending: (time, floor point) where they came into view
        self.unsure = True  # left/right labelling taken from few bodies, not yet confirmed
        self.votes = 0  # face checks in a row against the labelled torso (negative)
        self.known = False  # their descriptor has enough samples (refreshed only now and then)
        # Since when (usec) their left/right labelling has been a guess no evidence confirmed or
        # turned (their birth, revival, or the last evidence); None: not yet seen.
        self.guess_since: int | None = None


def predict(pos, vel, seen, t, max_usec) -> np.ndarray:
    """Where each track's skeleton pos (T, J, 3) is at time t: moved by its velocity (T, 3) for
    the time since it was seen, at most max_usec."""
    dt = np.minimum(t - seen, max_usec)
    return pos + (vel * dt[:, None])[:, None]


def body_costs(pred, rows, X, C, joints, mirrored, min_conf=_LOW):
    """For each body n: the mean distance between the predicted skeleton pred[rows[n]] and the
    body X[n] over `joints` confident (C >= min_conf) in the body, with the body as reported
    (d, joints against joints) and mirrored (dm, joints against mirrored); NaN where fewer
    than 2 joints are confident."""
    # A few bodies: every numpy call costs about a microsecond whatever its size, so few calls
    # (take, not fancy indexing; sums over x, y, z as a product with ones).
    K, N = len(joints), len(X)
    P = pred.take(rows, 0).take(joints, 1)  # (N, K, 3)
    ok = C.take(joints, 1) >= min_conf
    k = _sum(ok, 1)
    # both labellings in one pass: (N, 2, K, 3) against the prediction
    diff = X.take(np.concatenate((joints, mirrored)), 1).reshape(N, 2, K, 3)
    diff -= P[:, None]
    diff *= diff
    dist = np.sqrt(diff @ _ONES3)  # (N, 2, K)
    dist *= ok[:, None]
    d = _sum(dist, 2)
    d *= np.where(k >= 2, 1.0 / np.maximum(k, 1), np.nan)[:, None]
    return d[:, 0], d[:, 1]


def update_tracks(rows, P, C, t, pelvis, recent_usec, max_speed, pos, vel, conf, seen):
    """Take fused skeletons P (G, J, 3), C (G, J) into tracks rows (G,) (-1: not a track yet),
    in place: velocity smoothed from the pelvis step (from rest after a hide longer than
    recent_usec, clipped to max_speed mm/usec), skeleton, confidences and time last seen."""
    if np.count_nonzero(rows < 0):  # (a count: no reduction's set-up, the same answer)
        g = np.nonzero(rows >= 0)[0]
        if not len(g):
            return
        rows, P, C = rows[g], P[g], C[g]
    dt = t - seen.take(rows)
    v = P[:, pelvis] - pos[rows, pelvis]
    v *= (0.3 / np.maximum(dt, 1))[:, None]
    v += 0.7 * vel.take(rows, 0)
    s2 = np.square(v) @ _ONES3
    fast = s2 > max_speed * max_speed
    if np.count_nonzero(fast):
        v[fast] *= (max_speed / np.sqrt(s2[fast]))[:, None]
    hidden = dt > recent_usec
    if np.count_nonzero(hidden):
        v[hidden] = 0.0
    vel[rows] = v
    pos[rows] = P
    conf[rows] = C
    seen[rows] = t


def walk_starts(start, v_old, v_new, here, min_speed):
    """Where each track's current walk began (R, 3; NaN if it is not walking): start as it
    was, updated with its floor velocities before (v_old) and after (v_new) this frame (R, 3,
    mm per usec) and where each is now (here (R, 3)). A walk goes on while the speed stays
    above min_speed and the velocity keeps its direction from one frame to the next; it
    begins again (here) otherwise."""
    s_new = np.square(v_new) @ _ONES3
    fast = s_new > min_speed * min_speed
    same_way = (v_old * v_new) @ _ONES3 >= _SAME_WAY_COS * np.sqrt(
        (np.square(v_old) @ _ONES3) * s_new)
    going = fast & same_way & ~np.isnan(start[:, 0])
    return np.where(going[:, None], start, np.where(fast[:, None], here, np.nan))


def any_close(P, joint, gate_mm) -> bool:
    """Whether two of the skeletons P (G, J, 3) have `joint` closer than gate_mm."""
    x = P[:, joint]
    diff = x[:, None] - x[None]
    diff *= diff
    # every skeleton is at distance 0 from itself: more than G close pairs means two people
    return np.count_nonzero(diff @ _ONES3 < gate_mm * gate_mm) > len(x)


def track_flips(members, d, dm, has_ref, ratio, min_gain_mm):
    """Flip repair against the tracks: member n of a group with a reference is flipped when its
    torso distance as mirrored dm[n] beats the reported d[n] clearly (dm < ratio d and
    dm < d - min_gain_mm; NaN: not measured, not flipped). Returns the flipped members
    (P, S), agree (P,) (two or more members and none flipped) and how many groups have no
    reference and two or more members."""
    if not np.count_nonzero(members < 0):  # no padding (the common frame): S members each
        flipped = dm.take(members) < np.minimum(ratio * d.take(members),
                                                 d.take(members) - min_gain_mm)
        flipped &= has_ref[:, None]
        if members.shape[1] < 2:
            return flipped, np.zeros(len(members), bool), 0
        return flipped, has_ref & ~flipped.any(1), len(has_ref) - int(np.count_nonzero(has_ref))
    valid = members >= 0
    dn, dmn = d[members], dm[members]  # padding (-1) reads the last body: masked below
    flipped = dmn < np.minimum(ratio * dn, dn - min_gain_mm)
    flipped &= valid
    flipped &= has_ref[:, None]
    several = np.count_nonzero(valid, axis=1) >= 2
    agree = has_ref & several & ~flipped.any(1)
    return flipped, agree, int(np.count_nonzero(several & ~has_ref))


def torso_costs(pred: np.ndarray, torso: np.ndarray, torso_m: np.ndarray, okf: np.ndarray):
    """Mean distances (T, N) between predicted torsos (T, K, 3) and bodies' torsos (N, K, 3)
    over the body's confident joints (okf (N, K) as 0/1), for the body as reported and
    mirrored; bodies with fewer than 2 confident torso joints cost _BIG."""
    n = okf.sum(1)
    diff = pred[:, None] - torso[None]
    d = np.einsum("tnk,nk->tn", np.sqrt(np.einsum("tnki,tnki->tnk", diff, diff)), okf)
    diff = pred[:, None] - torso_m[None]
    dm = np.einsum("tnk,nk->tn", np.sqrt(np.einsum("tnki,tnki->tnk", diff, diff)), okf)
    scale = np.where(n >= 2, 1.0 / np.maximum(n, 1), np.nan)
    d *= scale
    dm *= scale
    return d, dm


class TrackedMatcher:
    name = "tracked"
    sensor_names: list[str] | None = None  # for the log lines only (build_fusion sets them)

    def _who(self, keys) -> str:
        """Bodies (sensor index, body id) as `sensor0 body 3, ...`, for a log line."""
        names = self.sensor_names or []
        return ", ".join(f"{names[k] if k < len(names) else k} body {b}" for k, b in sorted(keys))

    def __init__(self, joint_set: JointSet, n_sensors: int, isolated: str = "confirm",
                 gate_mm: float = 300.0, keep_gate_mm: float = 500.0, bonus_mm: float = 150.0,
                 confirm_evidence: int = 3, drop_after: int = 3, recent_usec: int = 300_000,
                 lost_usec: int = 60_000_000, revive_speed_mm_s: float = 1000.0,
                 revive_max_mm: float = 6000.0, dup_gate_mm: float = 200.0, dup_frames: int = 3,
                 facing_check: bool = True, revive_sigma_mm: float = 200.0,
                 revive_sigma_speed_mm_s: float = 300.0, revive_predict_usec: int = 400_000,
                 revive_sigma_max_mm: float = 3000.0, birth_cost: float = 19.0,
                 reid_weight: float = 0.4, reid_every: int = 3, revive_margin: float = 1.0,
                 pending_frames: int = 5, reid_batch: int = 10,
                 reid_young: int = 60, reid_known: int = 200, sensor_to_world=None,
                 unsure_checks: int = 3, mirror_cos: float = -0.2, up=None,
                 face_frames: int = 3):
        self.js = joint_set
        self.n_sensors = n_sensors
        self.isolated = isolated
        self.gate_mm = gate_mm
        self.keep_gate_mm = keep_gate_mm
        self.bonus_mm = bonus_mm
        self.confirm_evidence = 1 if isolated == "include" else confirm_evidence
        self.drop_after = drop_after
        self.recent_usec = recent_usec
        self.lost_usec = lost_usec
        self.revive_speed = revive_speed_mm_s / 1e6
        self.revive_max_mm = revive_max_mm
        self.dup_gate_mm = dup_gate_mm
        self.dup_frames = dup_frames
        self.face_check = facing_check  # revise a track's labelling when its face disagrees
        self.revive_sigma_mm = revive_sigma_mm
        self.revive_sigma_speed = revive_sigma_speed_mm_s / 1e6
        self.revive_predict_usec = revive_predict_usec
        self.reid_weight = reid_weight
        self.revive_sigma_max_mm = revive_sigma_max_mm
        self.birth_cost = birth_cost
        self.revive_margin = revive_margin
        self.pending_frames = pending_frames
        self.reid_every = reid_every
        self.reid_batch = reid_batch
        self.reid_young = reid_young  # evidence (bodies x frames) below which a track is new
        self.reid_known = reid_known  # descriptor samples (per bone) to know someone well
        self.bones = BoneLengths(joint_set)
        # Where each sensor stands (flip repair trusts bodies seen from behind).
        self._sensor_mm = None if sensor_to_world is None else np.array(
            [np.asarray(T, float)[:3, 3] for T in sensor_to_world])
        self.turned_by_sensor = 0
        # The world's up: the extrinsics' (floor, gravity) when given, else from the people.
        self.up = UpDirection(joint_set, None if up is None else np.asarray(up, float))
        self.unsure_checks = unsure_checks  # face checks in a row that turn a track
        self.face_frames = face_frames  # frames in a row a body's face must disagree
        self._face_runs: dict = {}  # (sensor, body_id) -> frames in a row its face disagreed
        # (sensor, body_id) -> the frame it was last relabelled in a track with a labelling
        # (the tracker's mirror image sticks to its body id), while it stays so
        self._was_relabelled: dict = {}
        self.mirror_cos = mirror_cos  # a mirror image faces its sensor at least this squarely
        self.segments = LabelSegments(joint_set)  # where each body track's labelling began
        self.turned_by_face = 0
        self.walk_every = 5  # frames between walking checks
        self._walk: FacingCheck | None = None
        self.turned_by_walking = 0
        self._persons: list[Track] = []
        self.bank = DescriptorBank(self.bones.n_groups)
        self._fresh: list[int] = []  # rows revived this frame (their reference is stale)
        self._pending_births: dict = {}  # clusters _revive could not call -> (t, xy)
        self._n_pending = 0
        self._n_eager = 0
        self._n_unsure = 0
        self._n_unknown = 0
        self._killed = False  # a track was ended outside _end_tracks
        self._buf: list = []  # bodies waiting to be measured for the descriptors
        self.torso = np.asarray(joint_set.torso_indices, np.int64)
        self._joints = np.arange(joint_set.n_joints)
        self.torso_m = joint_set.mirror[self.torso]
        self.pelvis = joint_set.pelvis_index
        J = joint_set.n_joints
        self.tracks: list[Track] = []  # with rows, in row order
        self.pos = np.zeros((0, J, 3))
        self.conf = np.zeros((0, J), np.uint8)
        self.vel = np.zeros((0, 3))  # mm per usec
        self.t = np.zeros(0, np.int64)  # when each track was last seen
        self.walk_from = np.zeros((0, 3))  # where each track's walk began (walk_starts)
        self.assoc: dict[tuple[int, int], list] = {}  # (sensor, body_id) -> [track, disagree]
        self.dup: dict = {}  # (older, younger) tracks -> consecutive frames seen as one person
        self.next_id = 1
        self.frame = 0
        self.held = 0  # bodies held out of the merge while their association is in doubt
        self.revived = 0
        # Stretches of output whose labelling evidence turned after the fact
        # (kinfuse.fuse.lookahead.Revision), collected only when a caller sets it to a list and
        # takes them away (the file pipeline's look-ahead).
        self.revisions: list | None = None

    # --- matching -----------------------------------------------------------------------------

    def step(self, t: int, obs: Observations) -> list[Group]:
        self.frame += 1
        self._t = t
        members: dict[Track, list[int]] = {}
        self._fresh = []
        # Per body: torso distance to its track as reported and mirrored (flip repair reads
        # these); NaN where not measured. The steady path replaces them whole.
        self._d = self._dm = np.full(obs.n, np.nan)
        if obs.n and not self.up.settled:
            self.up.update(obs.positions_mm, obs.confidence)
        if obs.n:
            keys = self._keys = list(zip(obs.sensor.tolist(), obs.body_id.tolist(), strict=True))
            if obs.right is None and self.up.vector is not None and self._sensor_mm is not None:
                obs.face_cos, obs.right = self._sides(t, keys, obs)
            free: list[int] = []
            if self.tracks:
                dt = t - self.t
                self._pred = predict(self.pos, self.vel, self.t, t, _MAX_EXTRAPOLATION_USEC)
                if not self._steady(obs, keys, dt, members):
                    free = self._assign(t, obs, keys, dt, *self._torsos(obs), members)
            else:
                free = list(range(obs.n))
            if self._n_pending:
                self._settle(t, members)
            if free:
                clusters = self._cluster(obs, free)
                if self.tracks and np.count_nonzero(t - self.t > self.recent_usec):
                    clusters = self._revive(t, obs, keys, clusters, members)
                for tr, m in self._births(keys, clusters):
                    members[tr] = m
                self._pending_births = {}
        return self._groups(members)

    def _torsos(self, obs):
        """Torso joints of every body as reported and mirrored, and which are confident."""
        return (obs.positions_mm[:, self.torso], obs.positions_mm[:, self.torso_m],
                (obs.confidence[:, self.torso] >= Confidence.LOW).astype(float))

    def _steady(self, obs, keys, dt, members) -> bool:
        """The common frame: every body still close to the active track it was associated with
        (distinct tracks per sensor). Costs only one distance per body."""
        assoc = [self.assoc.get(k) for k in keys]
        if None in assoc:
            return False
        tracks = [a[0] for a in assoc]
        if len(set(zip([k[0] for k in keys], map(id, tracks), strict=True))) < len(keys):
            return False
        rows = [tr.row for tr in tracks]
        if min(rows) < 0:
            return False
        rows = np.array(rows)
        if np.count_nonzero(dt.take(rows) > self.recent_usec):
            return False
        d, dm = body_costs(self._pred, rows, obs.positions_mm, obs.confidence, self.torso,
                           self.torso_m)
        c = np.fmin(d, dm)
        blind = np.isnan(c)
        if np.count_nonzero(blind):  # too few torso joints: all confident joints; none: the link
            idx = np.nonzero(blind)[0]
            d[idx], dm[idx] = self._all_joint_pairs(obs, idx, rows[idx])
            c[idx] = np.nan_to_num(np.fmin(d[idx], dm[idx]), nan=0.0)
        if np.count_nonzero(c <= self.gate_mm) < len(c):
            return False
        self._d, self._dm = d, dm
        for n, a in enumerate(assoc):
            a[1] = 0
            members.setdefault(a[0], []).append(n)
        return True

    def _all_joint_pairs(self, obs, idx, rows):
        """Pair distances over every confident joint, for bodies whose torso is not seen."""
        return body_costs(self._pred, rows, obs.positions_mm[idx], obs.confidence[idx],
                          self._joints, self.js.mirror)

    def _assign(self, t, obs, keys, dt, torso, torso_m, okf, members) -> list[int]:
        """The general frame: per sensor, Hungarian over all active tracks; then bodies nobody
        took are offered to the tracks not seen lately. Returns the bodies left over."""
        self._d, self._dm = np.full(obs.n, np.nan), np.full(obs.n, np.nan)
        d, dm = torso_costs(self._pred[:, self.torso], torso, torso_m, okf)
        cost = np.fmin(d, dm)
        blind = np.isnan(cost).all(0)
        if blind.any():  # too few torso joints: use every confident joint
            idx = np.nonzero(blind)[0]
            pos = obs.positions_mm[idx]
            ok_all = (obs.confidence[idx] >= Confidence.LOW).astype(float)
            d[:, idx], dm[:, idx] = torso_costs(self._pred, pos, pos[:, self.js.mirror], ok_all)
            cost[:, idx] = np.fmin(d[:, idx], dm[:, idx])
        cost[np.isnan(cost)] = _BIG
        for n in np.nonzero(blind)[0].tolist():  # no geometry at all: keep an existing link
            a = self.assoc.get(keys[n])
            if cost[0, n] >= _BIG and a is not None and a[0].alive and a[0].row >= 0:
                cost[a[0].row, n] = 0.0
        active = dt <= self.recent_usec
        active_cost = np.where(active[:, None], cost, _BIG)
        free: list[int] = []
        bounds = np.searchsorted(obs.sensor, np.arange(self.n_sensors + 1)).tolist()
        for s in range(self.n_sensors):
            lo, hi = bounds[s], bounds[s + 1]
            if hi > lo:
                self._assign_sensor(active_cost[:, lo:hi], lo, keys, members, free)
        for tr, m in members.items():
            for n in m:
                self._d[n], self._dm[n] = d[tr.row, n], dm[tr.row, n]
        if free:  # a body without a confident joint cannot start a person
            free = [n for n in free if (obs.confidence[n] >= Confidence.LOW).sum() >= 2]
        return free

    def _assign_sensor(self, C: np.ndarray, lo: int, keys, members, free):
        """Assign one sensor's bodies (columns of C, active tracks x bodies) to tracks."""
        n = C.shape[1]
        assoc = [self.assoc.get(keys[lo + j]) for j in range(n)]
        rows = [a[0].row if a is not None and a[0].alive else -1 for a in assoc]
        feasible = C <= self.gate_mm
        A = C.copy()
        for j, r in enumerate(rows):
            if r >= 0:
                feasible[r, j] = C[r, j] <= self.keep_gate_mm
                A[r, j] -= self.bonus_mm
        A[~feasible] = _BIG
        got = {}
        if feasible.any():
            rr, cc = feasible_assignment(A, feasible)
            got = {c: self.tracks[r] for r, c in zip(rr.tolist(), cc.tolist(), strict=True)}
        for j in range(n):
            body = lo + j
            tr = got.get(j)
            a = assoc[j]
            if a is not None and a[0].alive:
                if tr is a[0]:
                    a[1] = 0
                    members.setdefault(tr, []).append(body)
                    continue
                a[1] += 1
                if a[1] < self.drop_after:
                    self.held += 1
                    continue
            if a is not None:
                self._unlink(keys[body])
            if tr is None:
                free.append(body)
            else:
                self._link(keys[body], tr)
                members.setdefault(tr, []).append(body)

    def _identity_costs(self, t, rows, xy, L, W):
        """Cost (R, C) of candidates (C people appearing at time t (scalar or (C,)) at floor
        points xy (C, 3) (see _floor), bone lengths L (C, G) measured W (C, G) times) being the lost
        tracks rows (R,), and which pairs are
        feasible. The cost is -log of the Gaussian density of where the track would be now (a
        short constant-velocity step from where it was last seen; the spread grows with the
        time hidden) plus the proportions' log-likelihood ratio; a newcomer, appearing
        anywhere, costs birth_cost."""
        hidden = (np.asarray(t)[None] - self.t[rows][:, None]).astype(float)  # (R, C) or (R, 1)
        pred = self._floor(self.pos[rows][:, None, self.torso].mean(2)) + self._floor(
            self.vel[rows, None]) * np.minimum(hidden, self.revive_predict_usec)[..., None]
        d = np.sqrt(((pred - xy[None]) ** 2).sum(-1))
        sigma = np.minimum(self.revive_sigma_mm + self.revive_sigma_speed * hidden,
                           self.revive_sigma_max_mm)
        cost = 0.5 * (d / sigma) ** 2 + np.log(2 * np.pi * sigma**2)
        cost += self.reid_weight * self.bank.cost(rows, L, W)[0]
        gate = self.gate_mm + np.minimum(self.revive_speed * hidden, self.revive_max_mm)
        return cost, (d <= gate) & (cost < self.birth_cost)

    def _floor(self, X: np.ndarray) -> np.ndarray:
        """Points or velocities (..., 3) on the floor: without their component along up (the
        world's or the people's, kinfuse.fuse.up; all three axes while it is unknown)."""
        up = self.up.vector
        if up is None:
            return X
        return X - (X @ up)[..., None] * up

    def _choose(self, cost, feasible):
        """Optimal assignment of candidates (columns) to lost tracks or to being newcomers:
        per candidate the chosen row (-1: newcomer) and its margin over the next best option."""
        R, C = cost.shape
        choice = np.full(C, -1)
        margin = np.full(C, np.inf)
        if not feasible.any():
            return choice, margin
        births = np.full((C, C), _BIG)
        np.fill_diagonal(births, self.birth_cost)
        A = np.vstack([np.where(feasible, cost, _BIG), births])
        rr, cc = linear_sum_assignment(A)
        choice[cc] = np.where(rr < R, rr, -1)
        chosen = A[rr, cc]
        options = np.sort(np.vstack([A[:R], np.full((1, C), self.birth_cost)]), axis=0)
        second = np.where(np.isclose(options[0, cc], chosen), options[1, cc], options[0, cc])
        margin[cc] = second - chosen
        return choice, margin

    def _revive(self, t, obs, keys, clusters, members) -> list[list[int]]:
        """Offer the people nobody took (clusters of bodies) to the tracks not seen lately;
        return the clusters left over (those too close to call are marked pending)."""
        self._flush()
        lost = t - self.t > self.recent_usec
        if self._fresh:  # taken by a pending person this frame already
            lost[self._fresh] = False
        rows = np.nonzero(lost)[0]
        if not len(rows):
            return clusters
        flat = [n for c in clusters for n in c]
        which = np.repeat(np.arange(len(clusters)), [len(c) for c in clusters])
        xy = self._floor(obs.positions_mm[flat][:, self.torso].mean(1))  # (M, 3)
        k = np.bincount(which).astype(float)[:, None]
        cxy = np.stack([np.bincount(which, xy[:, i]) for i in range(3)], 1) / k
        L, W = self.bones.measure(obs.positions_mm[flat], obs.confidence[flat])
        Wc = np.zeros((len(clusters), L.shape[1]))
        Lc = np.zeros_like(Wc)
        np.add.at(Wc, which, W)
        np.add.at(Lc, which, L * W)
        Lc /= np.maximum(Wc, 1.0)
        cost, feasible = self._identity_costs(t, rows, cxy, Lc, Wc)
        choice, margin = self._choose(cost, feasible)
        left = []
        self._pending_births = {}
        for c, (r, m) in enumerate(zip(choice.tolist(), margin.tolist(), strict=True)):
            if m < self.revive_margin and self.pending_frames:
                self._pending_births[len(left)] = (t, cxy[c])  # too close to call: wait
                left.append(clusters[c])
            elif r < 0:
                left.append(clusters[c])
            else:
                self._take(self.tracks[rows[r]], clusters[c], keys, members)
        return left

    def _take(self, tr: Track, bodies: list[int], keys, members):
        """A lost track is back with these bodies."""
        self.revived += 1
        if tr.id is not None:
            _log.debug("%.2f s: person %d re-identified after %.1f s unseen (%s)", self._t / 1e6,
                       tr.id, (self._t - self.t[tr.row]) / 1e6,
                       self._who(keys[b] for b in bodies))
        self._fresh.append(tr.row)
        tr.unsure = True
        tr.guess_since = self._t  # labelled afresh: how they stood before says nothing now
        for body in bodies:
            self._link(keys[body], tr)
        members.setdefault(tr, []).extend(bodies)

    def _settle(self, t, members):
        """Pending people (a newcomer or one of several lost tracks, too close to call when
        they appeared): decide once the evidence they gathered since is clear, or in time."""
        pend = [tr for tr in members if tr.pending and tr.row >= 0]
        if not pend:
            return
        self._flush()
        rows = np.nonzero(t - self.t > self.recent_usec)[0]
        prow = np.array([tr.row for tr in pend])
        L, W = self.bank.query(prow)
        # Compared as they were when they came into view: waiting must not make them less
        # likely to be whom they looked like.
        cost, feasible = self._identity_costs(np.array([tr.appeared[0] for tr in pend]), rows,
                                              np.array([tr.appeared[1] for tr in pend]), L, W)
        choice, margin = self._choose(cost, feasible)
        for tr, r, m in zip(pend, choice.tolist(), margin.tolist(), strict=True):
            tr.pending -= 1
            if m < self.revive_margin and tr.pending > 0:
                continue
            tr.pending = 0
            if r >= 0:  # one of the lost: they take this person's bodies, it goes
                lost = self.tracks[rows[r]]
                bodies = members.pop(tr)
                for key in list(tr.keys):
                    self._link(key, lost)
                tr.alive = False
                self._killed = True
                lost.evidence += tr.evidence
                lost.unsure = True
                lost.guess_since = tr.guess_since
                self.revived += 1
                if lost.id is not None:
                    _log.debug("%.2f s: person %d re-identified after a wait (%s)", t / 1e6,
                               lost.id, self._who(lost.keys))
                self._fresh.append(lost.row)
                members[lost] = bodies

    def _link(self, key, tr: Track):
        old = self.assoc.get(key)
        if old is not None:
            old[0].keys.discard(key)
        self.assoc[key] = [tr, 0]
        tr.keys.add(key)

    def _unlink(self, key):
        a = self.assoc.pop(key, None)
        if a is not None:
            a[0].keys.discard(key)

    def _cluster(self, obs, free) -> list[list[int]]:
        """The bodies nobody took, grouped into people: one body per sensor, torsos close (to
        the cluster's first body, as reported or mirrored)."""
        clusters: list[list[int]] = []
        first = np.zeros(1, np.int64)
        for n in free:
            best, best_cost = None, self.gate_mm
            for c in clusters:
                if any(obs.sensor[m] == obs.sensor[n] for m in c):
                    continue
                first[0] = c[0]
                d, dm = body_costs(obs.positions_mm, first, obs.positions_mm[n:n + 1],
                                   obs.confidence[n:n + 1], self.torso, self.torso_m)
                cost = min(d[0], dm[0])
                if cost < best_cost:
                    best, best_cost = c, cost
            if best is None:
                clusters.append([n])
            else:
                best.append(n)
        return clusters

    def _births(self, keys, clusters):
        """New tentative tracks, one per cluster (pending the ones _revive could not call)."""
        born = []
        for i, c in enumerate(clusters):
            tr = Track(self.frame)
            tr.guess_since = self._t
            if i in self._pending_births:
                tr.pending = self.pending_frames
                tr.appeared = self._pending_births[i]
            for n in c:
                self._link(keys[n], tr)
            born.append((tr, c))
        return born

    def _groups(self, members: dict) -> list[Group]:
        groups = []
        persons = list(members)
        pending = eager = unsure = unknown = 0
        for tr, m in members.items():
            tr.evidence += len(m)
            if tr.pending or tr.unsure or not tr.known or tr.evidence < self.reid_young:
                pending += bool(tr.pending)
                eager += tr.pending or tr.evidence < self.reid_young
                unsure += tr.unsure
                unknown += not tr.known
            if not tr.confirmed and tr.evidence >= self.confirm_evidence and not tr.pending:
                tr.confirmed = True
                tr.id = self.next_id
                self.next_id += 1
                _log.debug("%.2f s: person %d born (%s)", self._t / 1e6, tr.id, self._who(tr.keys))
            output = tr.confirmed and not (self.isolated == "drop" and len(m) == 1)
            groups.append(Group(tr, m, tr.id, output))
        self._rows = np.array([tr.row for tr in persons], np.int64)
        self._persons = persons
        self._n_pending, self._n_eager, self._n_unsure = pending, eager, unsure
        self._n_unknown = unknown
        return groups

    def references(self, t: int, groups: list[Group]):
        """(P, J, 3) skeletons of the groups' tracks for the merge (predicted for walkers, as
        last seen for everyone else) and a (P,) mask of which exist."""
        rows = self._rows
        has = rows >= 0
        if self._fresh:  # just revived: where and how they stood before says nothing now
            has &= ~np.isin(rows, self._fresh)
        if not np.count_nonzero(has):
            return np.zeros((len(groups), self.js.n_joints, 3)), has
        # The merge's consensus: where a walker is now (one step of their velocity), but where
        # anyone else was last seen, as the paper matcher does. Walking goes on stride after
        # stride the same way; a step back or a lunge (0.4-0.6 m/s, issue 10) is over and
        # reversed within a second, where a smoothed velocity lags and overshoots. So only
        # someone who has gone a stride (_STRIDE_MM) one way faster than _WALKING is predicted.
        # Measured (floor world): tracked and paper now give the same output on stepback (60 s,
        # seed 1: 32.897 mm; 32.920 when everyone faster than _WALKING was predicted); it costs
        # the walkers a little (facing 60 s seed 1: 39.98 mm, was 39.80; paper 40.80).
        r = np.maximum(rows, 0)
        gone = self._floor(self.pos[r, self.pelvis]) - self.walk_from.take(r, 0)
        walking = np.square(gone) @ _ONES3 >= _STRIDE_MM * _STRIDE_MM  # NaN: not walking
        if not np.count_nonzero(walking):
            return self.pos.take(r, 0), has
        return np.where(walking[:, None, None], self._pred.take(r, 0), self.pos.take(r, 0)), has

    def flips(self, obs: Observations, members: np.ndarray, ref_mm: np.ndarray,
              has_ref: np.ndarray, detector) -> np.ndarray:
        """(P, S) flipped members: from the torso distances to the track as reported and
        mirrored that matching measured; new people by the detector's vote."""
        flipped, agree, todo = track_flips(members, self._d, self._dm, has_ref, detector.ratio,
                                           detector.min_gain_mm)
        if self._n_unsure:
            # Two sensors or more agreeing with the track, none relabelled: its labelling is right.
            for i in np.nonzero(agree)[0].tolist():
                self._persons[i].unsure = False
        if todo:
            vote = detector.detect(obs, members, np.zeros((len(members), self.js.n_joints, 3)),
                                   np.zeros(len(members), bool))
            flipped = np.where((~has_ref & ((members >= 0).sum(1) >= 2))[:, None], vote, flipped)
        if self._was_relabelled and not has_ref.all():
            flipped = self._carry_labels(members, has_ref, flipped)
        up = self.up.vector
        if up is None:
            return flipped
        if self.face_check:  # the face overrules the track and the vote
            flipped = detector.face_repair(obs, members, has_ref, flipped,
                                           self._lasting_faces(obs, members, has_ref, up))
        if self._sensor_mm is not None:
            flipped = self._mirror_model(obs, members, up, flipped)
        return flipped

    def _carry_labels(self, members, has_ref, flipped):
        """Members of groups without a reference (new or revived tracks) whose body was, last
        frame, in a track with a labelling keep the labelling it had there: a body tracker's
        left/right fit belongs to its body track, and an id swap (two people crossing in a
        sensor's view, the tracker following the wrong one) moves the whole body track, mirror
        image included, to the other person. Without this, a swapped mirror image starts a new
        track as reported, and a second sensor mirrored alike (both seeing the person from
        behind) then confirms it (issue 20's crowd: 5.5 s of one person mirrored where the paper
        matcher, following the body, relabelled it)."""
        keys = self._keys
        was = self._was_relabelled
        flipped = flipped.copy()
        for p in np.nonzero(~has_ref)[0].tolist():
            for s, n in enumerate(members[p].tolist()):
                if n >= 0 and was.get(keys[n], -_CARRY - 1) >= self.frame - _CARRY:
                    flipped[p, s] = True
        return flipped

    def _sides(self, t: int, keys: list, obs: Observations):
        """(face_cos (N,) or None without the face check, right (N,)) of the bodies as reported:
        the face against the torso (kinfuse.fuse.sides), and whether each body's label segment
        began facing away from its sensor (kinfuse.fuse.segments; every instant with bodies
        goes through it, so it follows each sensor's body tracks whatever the matching did)."""
        up = self.up.vector
        face = (face_torso_cos(obs.positions_mm, obs.confidence, up, self.js)
                if self.face_check else None)
        away = facing_sensor_cos(obs.positions_mm, self._sensor_mm[obs.sensor], up,
                                 self.js) <= self.mirror_cos
        return face, self.segments.update(t, keys, obs.positions_mm, obs.confidence, away)

    def _lasting_faces(self, obs, members, has_ref, up) -> np.ndarray:
        """face_flips (P, S) of the members, where a body of a known person counts as swapped
        only once its face has pointed against its labelled torso `face_frames` frames in a row:
        the face joints are small and often occluded yet MEDIUM (DESIGN.md), so one frame's nose
        behind the ears is noise as often as a swap, and relabelling a person's only body
        against their track turns the track."""
        face = face_flips(obs, members, up, self.js)
        valid = members >= 0
        against = (face == 1) & valid
        runs = self._face_runs
        new_runs = {}
        keys = self._keys
        for p, s in zip(*np.nonzero(against), strict=True):
            key = keys[members[p, s]]
            n = new_runs[key] = runs.get(key, 0) + 1
            if n < self.face_frames and has_ref[p]:
                face[p, s] = -1  # not yet: says nothing
        self._face_runs = new_runs
        return face

    def _mirror_model(self, obs, members, up, flipped):
        """With sensor poses: the tracker's mirror images are born facing their sensor. A
        labelling that makes a body mirrored whose label segment began facing away from its
        sensor (as reported; kinfuse.fuse.segments) is impossible; if the repair's is, and the
        other one is not, turn the group. Someone seen from behind and reported so settles
        their track's labelling. (Facing away now is not enough: a track mirrored from behind
        stays mirrored while the person turns to face the sensor, issue 10.)"""
        right = obs.right  # set by step() or ahead of it
        turned, settled = mirror_model(obs.positions_mm, members, obs.sensor, self._sensor_mm,
                                       up, self.js, self.mirror_cos, flipped, right)
        if turned.any():
            self.turned_by_sensor += int(np.count_nonzero(turned))
            # This frame is merged turned; the frames since the guess were mirrored.
            for i in np.nonzero(turned)[0].tolist():
                self._revise(self._persons[i], self._t - 1)
        if settled.any():
            for i in np.nonzero(settled)[0].tolist():
                tr = self._persons[i]
                tr.unsure = False
                tr.guess_since = self._t  # confirmed: a later turn does not reach back past now
        return flipped

    def _revise(self, tr: Track, last_usec: int):
        """Evidence turned tr's labelling: its output from the time its labelling became a
        guess up to last_usec was mirrored (kinfuse.fuse.lookahead). From now on its labelling
        rests on that evidence."""
        if self.revisions is not None and tr.id is not None and tr.guess_since is not None \
                and last_usec >= tr.guess_since:
            self.revisions.append(Revision(tr.id, tr.guess_since, last_usec))
        tr.guess_since = self._t

    # --- after merging ------------------------------------------------------------------------

    def update(self, t: int, groups: list[Group], obs: Observations, pos: np.ndarray,
               conf: np.ndarray) -> None:
        """Take the fused skeletons into the tracks; end tentative tracks nobody saw and lost
        tracks nobody saw for too long; merge duplicates; check facing."""
        rows = self._rows if groups else np.zeros(0, np.int64)
        all_old = rows.min() >= 0 if len(rows) else True
        self._remember_labels(groups, obs, rows)
        if len(rows):
            r = rows[rows >= 0]
            v_old = self._floor(self.vel.take(r, 0))
            # A long-hidden track starts again from rest: the mean velocity while hidden is not
            # how they walk now.
            update_tracks(rows, pos, conf, t, self.pelvis, self.recent_usec, _MAX_SPEED,
                          self.pos, self.vel, self.conf, self.t)
            self.walk_from[r] = walk_starts(self.walk_from.take(r, 0), v_old,
                                            self._floor(self.vel.take(r, 0)),
                                            self._floor(self.pos[r, self.pelvis]), _WALKING)
        if not all_old:
            old = rows >= 0
            new = np.nonzero(~old)[0]
            base = len(self.tracks)
            for k, i in enumerate(new.tolist()):
                groups[i].person.row = base + k
                self.tracks.append(groups[i].person)
            self.pos = np.concatenate([self.pos, pos[new]])
            self.conf = np.concatenate([self.conf, conf[new]])
            self.vel = np.concatenate([self.vel, np.zeros((len(new), 3))])
            self.t = np.concatenate([self.t, np.full(len(new), t, np.int64)])
            self.walk_from = np.concatenate([self.walk_from, np.full((len(new), 3), np.nan)])
            self.bank.append(len(new))
            rows = np.array([g.person.row for g in groups], np.int64)
        if groups and (self._n_eager or self.frame % self.reid_every == 0 and (
                self._n_unknown or self.frame % (10 * self.reid_every) == 0)):
            self._describe(groups, rows, obs, self.frame % self.reid_every != 0)
        if self.face_check and groups and self.frame % 3 == 0 and self.up.vector is not None:
            self._check_faces(groups, rows, pos, conf, obs.relabelled)
        if self.face_check and groups and self.frame % self.walk_every == 0 and (
                self.up.vector is not None):
            self._check_walking(groups, rows, pos, conf)
        if len(groups) > 1:
            self._merge_duplicates(groups, obs, pos)
        else:
            self.dup = {}
        self._end_tracks(t)

    def _remember_labels(self, groups: list[Group], obs: Observations, rows: np.ndarray):
        """Remember the bodies of established tracks (whose reference the flip repair used)
        relabelled this frame, forget those merged as reported (_carry_labels)."""
        was = self._was_relabelled
        if not groups or not (was or np.count_nonzero(obs.relabelled)):
            return
        fresh = set(self._fresh)
        keys = self._keys
        rel = obs.relabelled.tolist()
        for g, r in zip(groups, rows.tolist(), strict=True):
            if r >= 0 and r not in fresh:
                for n in g.members:
                    if rel[n]:
                        was[keys[n]] = self.frame
                    else:
                        was.pop(keys[n], None)
        if len(was) > 4 * max(len(keys), 8):  # bodies gone for good
            self._was_relabelled = {k: f for k, f in was.items() if f >= self.frame - _CARRY}

    def _check_faces(self, groups: list[Group], rows: np.ndarray, pos: np.ndarray,
                     conf: np.ndarray, relabelled: np.ndarray):
        """A track whose fused face keeps pointing against its labelled torso (`unsure_checks`
        checks in a row) has its whole labelling mirrored: turn its reference around, so that
        the flip repair relabels its bodies from now on. Any track, any time: the decision is
        revised whenever the evidence changes. (Walking direction is not evidence: people step
        back, lunge and turn in place.)

        Only groups none of whose bodies was relabelled count: a tracker that mirrors someone
        seen from behind puts the face on its camera's side of the head too (real k4abt fits a
        body facing the sensor, issue 10), so once the repair rightly swaps that body's labels
        its face points backwards and drags the fused face against a torso that is right. A
        relabelled body's face is the tracker's guess for the other labelling: no evidence."""
        c = face_torso_cos(pos, conf, self.up.vector, self.js)
        against = c <= -0.5
        if relabelled.any():  # groups with a relabelled body say nothing (NaN keeps the count)
            for i, g in enumerate(groups):
                if relabelled.take(g.members).any():
                    against[i] = False
                    c[i] = np.nan
        if not against.any() and not any(g.person.votes for g in groups):
            return
        for i, (g, bad) in enumerate(zip(groups, against.tolist(), strict=True)):
            tr = g.person
            if not bad:
                if c[i] >= 0.5:  # NaN (no face seen) keeps the count
                    tr.votes = 0
                continue
            tr.votes = min(tr.votes, 0) - 1
            if tr.votes > -self.unsure_checks:
                continue
            r = rows[i]
            self.pos[r] = self.pos[r][self.js.mirror]
            self.conf[r] = self.conf[r][self.js.mirror]
            self.turned_by_face += 1
            _log.debug("%.2f s: person %s left/right turned: the face pointed against the "
                       "labelled torso %d checks in a row", self._t / 1e6, tr.id,
                       self.unsure_checks)
            self._revise(tr, self._t)  # merged before the turn: this frame too
            tr.votes = 0
            tr.unsure = False

    def _check_walking(self, groups: list[Group], rows: np.ndarray, pos: np.ndarray,
                       conf: np.ndarray):
        """The paper matcher's facing check on the tracks (kinfuse.fuse.flip.FacingCheck): a
        track whose fused skeleton keeps facing against the way it moves, fast, is turned
        around, unless its fused face agrees with its labelled torso. Weak evidence, hence the
        checks in a row and the face's veto: people step back and lunge (issue 10), but a person
        stepping back with their face seen keeps labels whose face agrees. What it catches is
        the track mirrored from its start (a sensor behind alone first): every body after is
        relabelled to fit it, nothing pins it while no sensor reports the back as a back
        (DESIGN.md: seen from behind, sometimes reported facing the camera), and walking
        forwards is what people mostly do."""
        if self._walk is None:
            self._walk = FacingCheck(self.js, up=self.up.vector, every=1)
        persons = [g.person for g in groups]
        turn = self._walk.check(self.frame, persons, pos, self.vel.take(rows, 0) * 1e6, conf)
        if not turn:
            return
        # ... and only where the fused face clearly points against the labelled torso: a track
        # turned wrongly by walking backwards would need its face to agree with it too.
        c = face_torso_cos(pos[turn], conf[turn], self.up.vector, self.js)
        for i, against in zip(turn, (c <= -0.5).tolist(), strict=True):
            if not against:
                continue
            r = rows[i]
            self.pos[r] = self.pos[r][self.js.mirror]
            self.conf[r] = self.conf[r][self.js.mirror]
            self.turned_by_walking += 1
            _log.debug("%.2f s: person %s left/right turned: facing against the way they walk, "
                       "face agreeing", self._t / 1e6, groups[i].person.id)
            self._revise(groups[i].person, self._t)

    def _end_tracks(self, t: int):
        unseen = self.t < t
        n_unseen = np.count_nonzero(unseen)
        if not n_unseen and not self._killed:
            return
        self._killed = False
        if n_unseen:
            for i in np.nonzero(unseen)[0].tolist():
                tr = self.tracks[i]
                if not tr.confirmed or t - self.t[i] > self.lost_usec:
                    tr.alive = False
                    if tr.confirmed:
                        _log.debug("%.2f s: person %d ended: unseen for %.0f s", t / 1e6, tr.id,
                                   (t - self.t[i]) / 1e6)
        keep = np.array([tr.alive for tr in self.tracks], bool)
        if keep.all():
            return
        self._flush()  # rows are about to change
        for tr in self.tracks:
            if not tr.alive:
                for key in list(tr.keys):
                    self._unlink(key)
        self.tracks = [tr for tr in self.tracks if tr.alive]
        for i, tr in enumerate(self.tracks):
            tr.row = i
        self.pos, self.conf = self.pos[keep], self.conf[keep]
        self.vel, self.t = self.vel[keep], self.t[keep]
        self.walk_from = self.walk_from[keep]
        self.bank.keep(keep)

    def _describe(self, groups: list[Group], rows: np.ndarray, obs: Observations,
                  eager_only: bool = False):
        """Keep the member bodies for their tracks' descriptors (every frame for new and
        pending people, who must gather evidence fast); taken in batches (`_flush`)."""
        if eager_only:
            sel = [i for i, g in enumerate(groups)
                   if g.person.pending or g.person.evidence < self.reid_young]
        elif self.frame % (10 * self.reid_every):
            # Well-known people only now and then: more samples add little.
            sel = [i for i, g in enumerate(groups) if not g.person.known]
        else:
            sel = None
        if sel is not None:
            if not sel:
                return
            groups, rows = [groups[i] for i in sel], rows[sel]
        bodies = [n for g in groups for n in g.members]
        self._buf.append((np.repeat(rows, [len(g.members) for g in groups]),
                          obs.positions_mm[bodies], obs.confidence[bodies]))
        if len(self._buf) >= self.reid_batch:
            self._flush()

    def _flush(self):
        """Measure the kept bodies and take them into their tracks' descriptors (one batch:
        array code costs per call, not per body). Rows must still be valid."""
        if not self._buf:
            return
        rows, pos, conf = (np.concatenate(a) for a in zip(*self._buf, strict=True))
        self._buf = []
        L, W = self.bones.measure(pos, conf)
        self.bank.update(rows, L, W)
        u = np.unique(rows)
        for r, ok in zip(u.tolist(), (self.bank.n[u].min(1) >= self.reid_known).tolist(),
                         strict=True):
            self.tracks[r].known = ok

    def _merge_duplicates(self, groups: list[Group], obs: Observations, pos: np.ndarray):
        if not any_close(pos, self.pelvis, self.dup_gate_mm):  # nobody twice
            self.dup = {}
            return
        pelvis = pos[:, self.pelvis]
        diff = pelvis[:, None] - pelvis[None]
        close = np.einsum("abi,abi->ab", diff, diff) < self.dup_gate_mm**2
        counts = {}
        for i, j in np.argwhere(np.triu(close, 1)).tolist():
            a, b = groups[i].person, groups[j].person
            if set(obs.sensor[groups[i].members].tolist()) & set(
                    obs.sensor[groups[j].members].tolist()):
                continue  # one sensor sees both: two people
            d = np.sqrt(((pos[i, self.torso] - pos[j, self.torso]) ** 2).sum(-1)).mean()
            if d >= self.dup_gate_mm or not (a.alive and b.alive):
                continue
            old, young = (a, b) if (a.confirmed, -a.born) >= (b.confirmed, -b.born) else (b, a)
            n = counts[old, young] = self.dup.get((old, young), 0) + 1
            if n >= self.dup_frames or not young.confirmed:
                for key in list(young.keys):
                    self._link(key, old)
                young.alive = False
                self._killed = True
                old.evidence += young.evidence
                if young.id is not None:
                    _log.debug("%.2f s: person %d merged into person %s (one person, tracked "
                               "twice)", self._t / 1e6, young.id, old.id)
        self.dup = counts
