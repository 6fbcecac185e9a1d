"""Flip repair: find bodies whose left and right labels are swapped (the body tracker assumed the
person faced the sensor while they faced away) and relabel them before merging.

A body is compared, on its left/right joints only, with a reference skeleton as reported and
mirrored; it is flipped when the mirrored labelling fits clearly better. The reference is the
person's previous fused skeleton when there is one; for a new person it is the other bodies of
the group (majority vote; with two bodies that disagree the less confident one is relabelled);
the tracked matcher lets the face and the sensors' sides (kinfuse.fuse.sides) overrule both.
Nothing here assumes a world axis: "up" is given (kinfuse.fuse.up).
"""

from __future__ import annotations

import numpy as np

from kinfuse.fuse.sides import face_torso_cos, facing_sensor_cos, torso_facing
from kinfuse.fuse.up import UpDirection
from kinfuse.fuse.world import Observations
from kinfuse.skeleton import Confidence, JointSet

_LOW = int(Confidence.LOW)


class FlipDetector:
    """Flip repair against references (see the module doc). With `faces` (default), a member
    whose face points against its labelled torso is relabelled whatever the reference says
    (kinfuse.fuse.sides); `up` is the world's when known, else estimated from the bodies."""

    def __init__(self, joint_set: JointSet, ratio: float = 0.6, min_gain_mm: float = 40.0,
                 up: np.ndarray | None = None, faces: bool = True):
        self.js = joint_set
        self.up = UpDirection(joint_set, up)
        self.faces = faces
        mirror = joint_set.mirror
        self.lateral = np.nonzero(mirror != np.arange(joint_set.n_joints))[0]
        self.mirror = mirror
        self.lateral_mirrored = mirror[self.lateral]
        self.ratio = ratio
        self.min_gain_mm = min_gain_mm

    def _sides(self, obs: Observations, idx: np.ndarray):
        """Lateral joints of observations idx (...) as reported and mirrored, and a mask of
        joints confident in both labellings."""
        X = obs.positions_mm[idx[..., None], self.lateral]
        Xm = obs.positions_mm[idx[..., None], self.lateral_mirrored]
        c = obs.confidence[idx[..., None], self.lateral]
        cm = obs.confidence[idx[..., None], self.lateral_mirrored]
        return X, Xm, (c >= Confidence.LOW) & (cm >= Confidence.LOW)

    def _decide(self, d_norm: np.ndarray, d_mirr: np.ndarray) -> np.ndarray:
        return (d_mirr < self.ratio * d_norm) & (d_norm - d_mirr > self.min_gain_mm)

    def detect(self, obs: Observations, members: np.ndarray, ref_mm: np.ndarray,
               has_ref: np.ndarray) -> np.ndarray:
        """(P, S) mask of flipped members. members: (P, S) indices padded with -1; ref_mm:
        (P, J, 3) previous fused skeletons, used where has_ref (P,)."""
        valid = members >= 0
        flipped = np.zeros(members.shape, bool)
        if has_ref.any():
            d_norm, d_mirr = lateral_costs(obs.positions_mm, obs.confidence, members, ref_mm,
                                           self.lateral, self.lateral_mirrored)
            flipped = self._decide(d_norm, d_mirr) & valid & has_ref[:, None]
        todo = ~has_ref & (valid.sum(1) >= 2)
        if todo.any():
            for p in np.nonzero(todo)[0].tolist():
                flipped[p, : valid[p].sum()] = self._vote(obs, members[p][valid[p]])
        if self.faces:
            flipped = self.face_repair(obs, members, has_ref, flipped)
        return flipped

    def face_repair(self, obs: Observations, members: np.ndarray, has_ref: np.ndarray,
                    flipped: np.ndarray, face: np.ndarray | None = None) -> np.ndarray:
        """flipped (P, S) with every member whose face points against its labelled torso
        relabelled. Agreement is no evidence (a tracker may mirror the face too), except in a
        group without a reference where some member's swap shows: there the members whose face
        agrees are the ones to keep. face: face_flips' answer (P, S) if the caller has it."""
        if not self.up.settled:
            self.up.update(obs.positions_mm, obs.confidence)
        if self.up.vector is None or not len(members):
            return flipped
        if face is None:
            face = face_flips(obs, members, self.up.vector, self.js)
        swapped = face == 1
        if not swapped.any():
            return flipped
        flipped = flipped | swapped
        new = ~has_ref & swapped.any(1)
        if new.any():
            flipped[new] &= face[new] != 0
        return flipped

    def _vote(self, obs: Observations, idx: np.ndarray) -> np.ndarray:
        """Flipped members of one new group by pairwise majority (rare: new people only)."""
        X, Xm, ok = self._sides(obs, idx)  # (S, L, 3)
        both = ok[:, None] & ok[None]
        n = np.maximum(both.sum(-1), 1)
        d_norm = (np.sqrt(((X[:, None] - X[None]) ** 2).sum(-1)) * both).sum(-1) / n
        d_mirr = (np.sqrt(((Xm[:, None] - X[None]) ** 2).sum(-1)) * both).sum(-1) / n
        votes = self._decide(d_norm, d_mirr)
        np.fill_diagonal(votes, False)
        S = len(idx)
        flipped = votes.sum(1) > (S - 1) / 2
        if flipped.sum() * 2 >= S and S == 2:
            # Two bodies that are mirror images of each other: relabel the less confident one.
            score = obs.confidence[idx].sum(1)
            flipped = np.zeros(S, bool)
            flipped[1 if score[1] <= score[0] else 0] = True
        return flipped

    def relabel(self, obs: Observations, which: np.ndarray) -> None:
        """Swap left and right of the observations `which` (indices) in place."""
        which = np.asarray(which, np.int64)
        swap = (which[:, None], self.mirror)
        obs.positions_mm[which] = obs.positions_mm[swap]
        obs.quat_wxyz[which] = obs.quat_wxyz[swap]
        obs.confidence[which] = obs.confidence[swap]
        obs.relabelled[which] = True
        obs.face_cos = obs.right = None  # they were of the bodies as reported


def lateral_costs(X, C, members, ref, lateral, lateral_m):
    """For each member members[p, s] (-1: padding, costs 0): the mean distance (P, S) between
    its lateral joints and those of the reference skeleton ref[p], over joints confident in
    both labellings, with the body as reported (first) and mirrored (second)."""
    P, S = members.shape
    L = len(lateral)
    both = np.concatenate((lateral, lateral_m))
    at = (members[..., None], both)  # padding (-1) reads the last body: masked below
    ok = (C[at] >= _LOW).reshape(P, S, 2, L).all(2)
    ok &= (members >= 0)[..., None]
    diff = X[at].reshape(P, S, 2, L, 3) - ref[:, None, None, lateral]
    d = np.einsum("psmk,psk->psm", np.sqrt(np.einsum("psmki,psmki->psmk", diff, diff)), ok)
    d /= np.maximum(np.count_nonzero(ok, axis=2), 1)[..., None]
    return d[..., 0], d[..., 1]


def mirror_model(X, members, sensor, sensor_mm, up, joint_set: JointSet, mirror_cos, flipped,
                 right=None):
    """The tracker's mirror images face their sensor: a member facing away from its sensor
    (cosine <= mirror_cos about `up`; sensor_mm (S, 3) where each sensor stands) cannot be the
    mirrored one. Per group, when the repair's labelling (flipped (P, S), in place) is
    impossible and the turned one is not, turn it. Returns which groups (P,) turned and which
    groups (P,) someone facing away pins the labelling of. right (N,), if given, replaces
    "faces away now" per body: the bodies known to be labelled right (the tracked matcher's
    label segments, kinfuse.fuse.segments: a mirrored track turns with the person).

    This is the sensors' evidence of kinfuse.fuse.sides: sensors on different sides of a person
    cannot all see the back, so one of them sees the person facing away and pins the labelling
    for all; sensors that all see the back pin nothing (each labelling faces them)."""
    valid = members >= 0
    idx = members[valid]
    away = np.zeros(members.shape, bool)
    if right is None:
        away[valid] = facing_sensor_cos(X[idx], sensor_mm[sensor[idx]], up,
                                        joint_set) <= mirror_cos
    else:
        away[valid] = right[idx]
    if not away.any():
        return np.zeros(len(members), bool), np.zeros(len(members), bool)
    # A few groups: plain Python on lists beats a dozen small array calls.
    settled = []
    turned = np.zeros(len(members), bool)
    for p, (a_row, f_row) in enumerate(zip(away.tolist(), flipped.tolist(), strict=True)):
        bad_flip = any(a and f for a, f in zip(a_row, f_row, strict=True))  # the repair's
        bad_keep = any(a and not f for a, f in zip(a_row, f_row, strict=True))  # the other
        if bad_flip and not bad_keep:
            flipped[p] ^= valid[p]
            turned[p] = True
        settled.append(any(a_row) and not (bad_flip and bad_keep))
    return turned, np.array(settled, bool)


def face_flips(obs: Observations, members: np.ndarray, up: np.ndarray, joint_set: JointSet,
               cos_max: float = -0.5, cos_min: float = 0.5) -> np.ndarray:
    """(P, S) per member: 1 where its face and its labelled torso point opposite ways (its
    lateral labels are swapped), 0 where they agree, -1 where the face says nothing (see
    kinfuse.fuse.sides: a tracker swapping labels leaves the face where it is)."""
    valid = members >= 0
    out = np.full(members.shape, -1, np.int8)
    idx = members[valid]
    # every body of the instant (row by row the same numbers): the sensors' test asks
    # kinfuse.fuse.sides for the same bodies' torsos next, and gets them without a second pass
    c = obs.face_cos
    if c is None:
        c = face_torso_cos(obs.positions_mm, obs.confidence, up, joint_set)
    c = c.take(idx)
    out[valid] = np.where(c <= cos_max, 1, np.where(c >= cos_min, 0, -1))
    return out


class FacingCheck:
    """The paper matcher's track-wide correction: a person whose fused skeleton keeps facing
    against the direction they walk (`bad_checks` checks in a row, one every `every` frames,
    while faster than `min_speed_mm_s`) has their labelling turned around (`check` names them).

    Walking direction is weak evidence (people step back, lunge and turn in place),
    so it can never override the face: a person whose face agrees with their labelled torso is
    not turned. "Up" and "horizontal" come from the people (kinfuse.fuse.up) unless given."""

    def __init__(self, joint_set: JointSet, min_speed_mm_s: float = 400.0, bad_checks: int = 3,
                 every: int = 5, up: np.ndarray | None = None):
        self.js = joint_set
        self.min_speed = min_speed_mm_s
        self.bad_checks = bad_checks
        self.every = every
        self.up = UpDirection(joint_set, up)
        self.bad: dict = {}
        self.turned = 0

    def check(self, frame: int, persons: list, pos_mm: np.ndarray, vel_mm_s: np.ndarray,
              conf: np.ndarray | None = None) -> list[int]:
        """Indices of `persons` (handles) to turn around; pos (P, J, 3), vel (P, 3), conf
        (P, J) of the fused skeletons (all confident when not given)."""
        if conf is None:
            conf = np.full(pos_mm.shape[:2], int(Confidence.MEDIUM), np.uint8)
        self.up.update(pos_mm, conf)
        if frame % self.every or not persons or self.up.vector is None:
            return []
        up = self.up.vector
        v = np.asarray(vel_mm_s, float)
        v = v - (v @ up)[:, None] * up
        speed = np.sqrt((v * v).sum(1))
        dot = (torso_facing(pos_mm, up, self.js) * v).sum(1) / np.maximum(speed, 1e-9)
        face = face_torso_cos(pos_mm, conf, up, self.js)
        against = (dot < -0.5) & ~(face > 0.0)  # the face agreeing vetoes the turn
        prev = (np.array([self.bad.get(p, 0) for p in persons]) if self.bad
                else np.zeros(len(persons), np.int64))
        n = np.where(speed > self.min_speed, np.where(against, prev + 1, 0), prev)
        hit = n >= self.bad_checks
        n[hit] = 0
        turn = np.nonzero(hit)[0].tolist()
        # Only people with bad checks in a row are remembered (usually nobody).
        self.bad = {p: c for p, c in zip(persons, n.tolist(), strict=True) if c}
        self.turned += len(turn)
        return turn
