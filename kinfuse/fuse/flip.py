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

from kinfuse.fuse.kernels import (
    LOW,
    facing_sensor_cos_into,
    facing_xy_into,
    lateral_costs,
    mirror_bodies,
)
from kinfuse.fuse.world import Observations
from kinfuse.skeleton import Confidence, JointSet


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
            d_norm, d_mirr = np.empty(members.shape), np.empty(members.shape)
            lateral_costs(obs.positions_mm, obs.confidence, members, ref_mm, self.lateral,
                          self.lateral_mirrored, LOW, d_norm, d_mirr)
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
        mirror_bodies(np.asarray(which, np.int64), self.mirror, obs.positions_mm, obs.quat_wxyz,
                      obs.confidence, obs.relabelled)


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
    out = np.empty((len(pos_mm), 2))
    facing_xy_into(pos_mm, *facing_joints(joint_set), out)
    return out


def facing_sensor_cos(pos_mm: np.ndarray, sensor_xy: np.ndarray,
                      joint_set: JointSet) -> np.ndarray:
    """(N,) cosine between where bodies (N, J, 3) face as labelled and the direction to their
    sensors (N, 2) on the floor. A tracker's mirror image of someone seen from behind faces
    its sensor (cosine near 1); a body labelled facing away (negative) was seen from behind
    and labelled right."""
    out = np.empty(len(pos_mm))
    facing_sensor_cos_into(pos_mm, np.asarray(sensor_xy, float), *facing_joints(joint_set), out)
    return out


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
