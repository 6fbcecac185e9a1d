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
            idx = np.where(valid, members, 0)
            X, Xm, ok = self._sides(obs, idx)  # (P, S, L, 3), (P, S, L)
            R = ref_mm[:, None, self.lateral]
            n = np.maximum(ok.sum(-1), 1)
            d_norm = (np.sqrt(((X - R) ** 2).sum(-1)) * ok).sum(-1) / n
            d_mirr = (np.sqrt(((Xm - R) ** 2).sum(-1)) * ok).sum(-1) / n
            flipped = self._decide(d_norm, d_mirr) & valid & has_ref[:, None]
        for p in np.nonzero(~has_ref & (valid.sum(1) >= 2))[0]:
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
        m = self.mirror
        obs.positions_mm[which] = obs.positions_mm[which][:, m]
        obs.quat_wxyz[which] = obs.quat_wxyz[which][:, m]
        obs.confidence[which] = obs.confidence[which][:, m]
        obs.relabelled[which] = True


def facing_xy(pos_mm: np.ndarray, joint_set: JointSet) -> np.ndarray:
    """Horizontal facing directions (P, 2) of skeletons (P, J, 3) in a z-up world: the cross
    product of the right-to-left hip and shoulder axis with the spine's up direction."""
    i = joint_set.index
    names = joint_set.joint_names
    if "HIP_LEFT" in names:
        left = [i("HIP_LEFT"), i("SHOULDER_LEFT")]
        right = [i("HIP_RIGHT"), i("SHOULDER_RIGHT")]
        top = i("NECK")
    else:
        left = [i("HipLeft"), i("ShoulderLeft")]
        right = [i("HipRight"), i("ShoulderRight")]
        top = i("Neck")
    lateral = (pos_mm[:, left] - pos_mm[:, right]).sum(1)
    up = pos_mm[:, top] - pos_mm[:, joint_set.pelvis_index]
    f = np.cross(lateral, up)[:, :2]
    n = np.linalg.norm(f, axis=1, keepdims=True)
    return np.divide(f, n, out=np.zeros_like(f), where=n > 0)
