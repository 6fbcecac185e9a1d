"""Merging: one skeleton per group from its members, every group of a frame at once.

Per joint, the confidence-weighted average of the paper generalised to N sources (weights per
Confidence level, default NONE 0, LOW 0.25, MEDIUM 0.5, HIGH 1). A source joint far from the
consensus (the weighted mean of the sources and the person's predicted skeleton) is
down-weighted by a Cauchy factor 1 / (1 + (r / sigma)^2), so one bad joint cannot drag
the merge. Orientations are sign-aligned weighted quaternion means (always a valid rotation).
Joints where every weight is 0 keep confidence NONE (their position is the plain mean).
"""

from __future__ import annotations

import numpy as np

from kinfuse.errors import UsageError
from kinfuse.fuse.kernels import merge_groups
from kinfuse.fuse.world import Observations
from kinfuse.skeleton import DEFAULT_WEIGHTS


class Merger:
    def __init__(self, weights=None, sigma_mm: float = 80.0, ref_weight: float = 2.0,
                 iterations: int = 1):
        w = DEFAULT_WEIGHTS if weights is None else np.asarray(weights, dtype=float)
        if w.shape != (4,) or (w < 0).any():
            raise UsageError("merge weights must be 4 non-negative numbers for NONE, LOW, MEDIUM, HIGH")
        self.weights = w
        self.sigma_mm = sigma_mm
        self.ref_weight = ref_weight
        self.iterations = iterations
        self._inv_sigma2 = 1.0 / sigma_mm**2

    def merge(self, obs: Observations, members: np.ndarray, ref_mm: np.ndarray | None = None,
              has_ref: np.ndarray | None = None):
        """members (P, S) padded with -1 on the right -> positions (P, J, 3), quat_wxyz
        (P, J, 4), confidence (P, J) uint8. ref_mm (P, J, 3): each person's predicted skeleton,
        part of the consensus where has_ref (P,)."""
        if members.shape[1] == 1:
            idx = members[:, 0]
            return obs.positions_mm[idx], obs.quat_wxyz[idx], obs.confidence[idx]
        P, J = len(members), obs.positions_mm.shape[1]
        if has_ref is None:
            ref_mm, has_ref = np.zeros((P, J, 3)), np.zeros(P, bool)
        pos, quat, conf = np.empty((P, J, 3)), np.empty((P, J, 4)), np.empty((P, J), np.uint8)
        merge_groups(obs.positions_mm, obs.quat_wxyz, obs.confidence, members, self.weights,
                     ref_mm, has_ref, self.ref_weight, self._inv_sigma2, self.iterations,
                     pos, quat, conf)
        return pos, quat, conf
