"""Flip repair: find bodies whose left and right labels are swapped (the body tracker assumed the
person faced the sensor while they faced away) and relabel them before merging.

A body is compared, on its left/right joints only, with a reference skeleton as reported and
mirrored; it is flipped when the mirrored labelling fits clearly better. The reference is the
person's previous fused skeleton when there is one; for a new person it is the other bodies of
the group (majority vote; with two bodies that disagree the less confident one is relabelled,
and the tracker's facing-versus-walking check corrects a wrong guess later).
"""

from __future__ import annotations

import numpy as np

from kinfuse.fuse.world import Observations
from kinfuse.skeleton import Confidence, JointSet

_LOW = int(Confidence.LOW)


class FlipDetector:
    def __init__(self, joint_set: JointSet, ratio: float = 0.6, min_gain_mm: float = 40.0):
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


_FACING_JOINTS: dict[str, tuple] = {}


def facing_joints(joint_set: JointSet) -> tuple[np.ndarray, np.ndarray, int, int]:
    """Left hip and shoulder, their right counterparts, neck and pelvis indices (cached)."""
    known = _FACING_JOINTS.get(joint_set.name)
    if known is None:
        i = joint_set.index
        names = (("HIP_LEFT", "SHOULDER_LEFT", "HIP_RIGHT", "SHOULDER_RIGHT", "NECK")
                 if "HIP_LEFT" in joint_set.joint_names else
                 ("HipLeft", "ShoulderLeft", "HipRight", "ShoulderRight", "Neck"))
        hl, sl, hr, sr, neck = (i(n) for n in names)
        known = _FACING_JOINTS[joint_set.name] = (
            np.array([hl, sl]), np.array([hr, sr]), neck, joint_set.pelvis_index)
    return known


def facing_xy(pos_mm: np.ndarray, joint_set: JointSet) -> np.ndarray:
    """Horizontal facing directions (P, 2) of skeletons (P, J, 3) in a z-up world: the cross
    product of the right-to-left hip and shoulder axis with the spine's up direction."""
    return _facing(pos_mm, *facing_joints(joint_set))


def _facing(X, left, right, top, pelvis) -> np.ndarray:
    """Horizontal facing direction (N, 2) of skeletons X (N, J, 3) in a z-up world: the cross
    product of the right-to-left axis (summed over the joint pairs left/right) with the
    pelvis-to-top direction, normalised."""
    f = _facing_raw(X.take(_facing_sel(left, right, top, pelvis), 1), len(left))
    return f / np.maximum(np.sqrt(np.square(f) @ _ONES2), 1e-9)[:, None]


def _facing_sel(left, right, top, pelvis) -> np.ndarray:
    return np.concatenate((left, right, [top, pelvis]))


def _facing_raw(Y, k) -> np.ndarray:
    """Unnormalised horizontal facing (N, 2) from Y (N, 2 k + 2, 3): k left joints, their k
    right counterparts, the top and the pelvis."""
    lat = Y[:, 0] - Y[:, k]  # (N, 3) right to left, summed over the pairs
    for i in range(1, k):
        lat += Y[:, i] - Y[:, k + i]
    up = Y[:, -2] - Y[:, -1]
    # (lat x up) on the floor: x = ly uz - lz uy, y = lz ux - lx uz
    f = lat.take(_CROSS_A, 1)
    f *= up.take(_CROSS_B, 1)
    f -= lat.take(_CROSS_C, 1) * up.take(_CROSS_D, 1)
    return f


_CROSS_A, _CROSS_B, _CROSS_C, _CROSS_D = [1, 2], [2, 0], [2, 0], [1, 2]
_ONES2 = np.ones(2)


def facing_sensor_cos(pos_mm: np.ndarray, sensor_xy: np.ndarray,
                      joint_set: JointSet) -> np.ndarray:
    """(N,) cosine between where bodies (N, J, 3) face as labelled and the direction to their
    sensors (N, 2) on the floor. A tracker's mirror image of someone seen from behind faces
    its sensor (cosine near 1); a body labelled facing away (negative) was seen from behind
    and labelled right."""
    return _facing_sensor_cos(pos_mm, None, np.asarray(sensor_xy, float),
                              *facing_joints(joint_set))


def _facing_sensor_cos(X, idx, sensor_xy, left, right, top, pelvis) -> np.ndarray:
    """facing_sensor_cos of bodies X[idx] (all of X with idx None)."""
    sel = _facing_sel(left, right, top, pelvis)
    Y = (X if idx is None else X.take(idx, 0)).take(sel, 1)
    f = _facing_raw(Y, len(left))
    to = sensor_xy - Y[:, -1, :2]
    # f / max(|f|, 1e-9) . to / max(|to|, 1e-9)
    n2 = np.maximum(np.square(f) @ _ONES2, 1e-18)
    n2 *= np.maximum(np.square(to) @ _ONES2, 1e-18)
    f *= to
    return (f @ _ONES2) / np.sqrt(n2)


def mirror_model(X, members, sensor, sensor_xy, joints, mirror_cos, flipped):
    """The tracker's mirror images face their sensor: a member facing away from its sensor
    (cosine <= mirror_cos) cannot be the mirrored one. Per group, when the repair's labelling
    (flipped (P, S), in place) is impossible and the turned one is not, turn it. Returns how
    many groups turned and which groups (P,) someone facing away pins the labelling of.
    joints: facing_joints of the joint set."""
    valid = members >= 0
    if members.min() >= 0:
        idx = members.ravel()
        away = (_facing_sensor_cos(X, idx, sensor_xy.take(sensor.take(idx), 0), *joints)
                <= mirror_cos).reshape(members.shape)
    else:
        idx = members[valid]
        away = np.zeros(members.shape, bool)
        away[valid] = _facing_sensor_cos(X, idx, sensor_xy.take(sensor.take(idx), 0),
                                         *joints) <= mirror_cos
    if not away.any():
        return 0, np.zeros(len(members), bool)
    # A few groups: plain Python on lists beats a dozen small array calls.
    settled = []
    turned = 0
    for p, (a_row, f_row) in enumerate(zip(away.tolist(), flipped.tolist(), strict=True)):
        bad_flip = any(a and f for a, f in zip(a_row, f_row, strict=True))  # the repair's
        bad_keep = any(a and not f for a, f in zip(a_row, f_row, strict=True))  # the other
        if bad_flip and not bad_keep:
            flipped[p] ^= valid[p]
            turned += 1
        settled.append(any(a_row) and not (bad_flip and bad_keep))
    return turned, np.array(settled, bool)


def seen_from_behind(pos_mm: np.ndarray, sensor_xy: np.ndarray, joint_set: JointSet,
                     cos_max: float = -0.5) -> np.ndarray:
    """(N,) bodies whose labelling faces away from their sensors: seen from behind and
    reported so (see facing_sensor_cos)."""
    return facing_sensor_cos(pos_mm, sensor_xy, joint_set) < cos_max


class FacingCheck:
    """People walk forwards: a person whose fused skeleton keeps facing against the direction
    they walk (`bad_checks` checks in a row, one every `every` frames, while faster than
    `min_speed_mm_s`) has the labelling of their whole track mirrored; `check` names them so
    the matcher can turn their reference around (flip repair then relabels their bodies)."""

    def __init__(self, joint_set: JointSet, min_speed_mm_s: float = 400.0, bad_checks: int = 3,
                 every: int = 5):
        self.js = joint_set
        self.min_speed = min_speed_mm_s
        self.bad_checks = bad_checks
        self.every = every
        self.bad: dict = {}
        self.turned = 0

    def check(self, frame: int, persons: list, pos_mm: np.ndarray, vel_mm_s: np.ndarray) -> list[int]:
        """Indices of `persons` (handles) to turn around; pos (P, J, 3), vel (P, 2 or 3)."""
        if frame % self.every or not persons:
            return []
        v = vel_mm_s[:, :2]
        speed = np.sqrt((v * v).sum(1))
        dot = (facing_xy(pos_mm, self.js) * v).sum(1) / np.maximum(speed, 1e-9)
        prev = (np.array([self.bad.get(p, 0) for p in persons]) if self.bad
                else np.zeros(len(persons), np.int64))
        n = np.where(speed > self.min_speed, np.where(dot < -0.5, prev + 1, 0), prev)
        hit = n >= self.bad_checks
        n[hit] = 0
        turn = np.nonzero(hit)[0].tolist()
        # Only people with bad checks in a row are remembered (usually nobody).
        self.bad = {p: c for p, c in zip(persons, n.tolist(), strict=True) if c}
        self.turned += len(turn)
        return turn
