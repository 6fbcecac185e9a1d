"""Merging: one skeleton per group from its members, every group of a frame at once.

Per joint, the confidence-weighted average of the paper generalised to N sources (weights per
Confidence level, default NONE 0, LOW 0.25, MEDIUM 0.5, HIGH 1). A source joint far from the
consensus (the weighted mean of the sources and the person's predicted skeleton) is
down-weighted by a Cauchy factor 1 / (1 + (r / sigma)^2), twice, so one bad joint cannot drag
the merge. Orientations are sign-aligned weighted quaternion means (always a valid rotation).
Joints where every weight is 0 keep confidence NONE (their position is the plain mean).
"""

from __future__ import annotations

import numpy as np

from kinfuse.errors import UsageError
from kinfuse.fuse.world import Observations
from kinfuse.geometry import quat_weighted_mean
from kinfuse.skeleton import DEFAULT_WEIGHTS, Confidence


class Merger:
    def __init__(self, weights=None, sigma_mm: float = 100.0, ref_weight: float = 0.5,
                 iterations: int = 2):
        w = DEFAULT_WEIGHTS if weights is None else np.asarray(weights, dtype=float)
        if w.shape != (4,) or (w < 0).any():
            raise UsageError("merge weights must be 4 non-negative numbers for NONE, LOW, MEDIUM, HIGH")
        self.weights = w
        self.sigma_mm = sigma_mm
        self.ref_weight = ref_weight
        self.iterations = iterations

    def merge(self, obs: Observations, members: np.ndarray, ref_mm: np.ndarray | None = None,
              has_ref: np.ndarray | None = None):
        """members (P, S) padded with -1 -> positions (P, J, 3), quat_wxyz (P, J, 4),
        confidence (P, J) uint8."""
        valid = members >= 0
        if members.shape[1] == 1:
            idx = members[:, 0]
            return obs.positions_mm[idx], obs.quat_wxyz[idx], obs.confidence[idx]
        idx = np.where(valid, members, 0)
        X = obs.positions_mm[idx]  # (P, S, J, 3)
        C = obs.confidence[idx] * valid[:, :, None]  # (P, S, J)
        w0 = self.weights[C] * valid[:, :, None]
        wsum = w0.sum(1)  # (P, J)
        w = w0
        multi = valid.sum(1) > 1
        if multi.any() and self.iterations:
            if has_ref is not None and has_ref.any():
                rw = (self.ref_weight * has_ref)[:, None]  # (P, 1)
                ref_term = rw[..., None] * ref_mm
            else:
                rw, ref_term = 0.0, 0.0
            for _ in range(self.iterations):
                den = w.sum(1) + rw
                m = ((w[..., None] * X).sum(1) + ref_term) / np.maximum(den, 1e-12)[..., None]
                r2 = ((X - m[:, None]) ** 2).sum(-1) / self.sigma_mm**2
                w = w0 / (1.0 + r2)
        wn = w.sum(1)
        some = wn > 0
        plain = (X * valid[:, :, None, None]).sum(1) / valid.sum(1)[:, None, None]
        pos = np.where(some[..., None], (w[..., None] * X).sum(1) / np.where(some, wn, 1)[..., None],
                       plain)
        quat = quat_weighted_mean(np.moveaxis(obs.quat_wxyz[idx], 1, 0), np.moveaxis(w, 1, 0))
        conf = np.where(wsum > 0, C.max(1), Confidence.NONE).astype(np.uint8)
        return pos, quat, conf
