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
from kinfuse.fuse.world import Observations
from kinfuse.skeleton import DEFAULT_WEIGHTS, Confidence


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
        """members (P, S) padded with -1 -> positions (P, J, 3), quat_wxyz (P, J, 4),
        confidence (P, J) uint8."""
        if members.shape[1] == 1:
            idx = members[:, 0]
            return obs.positions_mm[idx], obs.quat_wxyz[idx], obs.confidence[idx]
        X = obs.positions_mm[members]  # (P, S, J, 3); padding (-1) gathers the last body,
        C = obs.confidence[members]  # (P, S, J)           weighted 0 below
        padded = members.min() < 0
        if padded:
            C[members < 0] = Confidence.NONE
        w0 = self.weights[C]
        w = w0
        if self.iterations and has_ref is not None and has_ref.any():
            rw = (self.ref_weight * has_ref)[:, None]
            ref_term = ref_mm * rw[..., None]
            for _ in range(self.iterations):
                den = w.sum(1)
                den += rw
                m = np.einsum("psj,psji->pji", w, X)
                m += ref_term
                m /= np.maximum(den, 1e-12, out=den)[..., None]
                e = np.einsum("psji,psji->psj", r := X - m[:, None], r)
                e *= self._inv_sigma2
                e += 1.0
                w = w0 / e
        wn = w.sum(1)  # (P, J)
        pos = np.einsum("psj,psji->pji", w, X)
        pos /= np.maximum(wn, 1e-12)[..., None]
        empty = wn <= 0
        any_empty = empty.any()
        if any_empty:  # every source NONE (or weighted 0): the plain mean, confidence NONE
            valid = members >= 0
            plain = np.einsum("ps,psji->pji", valid, X) / valid.sum(1)[:, None, None]
            pos[empty] = plain[empty]
        Q = obs.quat_wxyz[members]  # (P, S, J, 4)
        # Sign-align to the first source (always valid) by signing the weights; normalise.
        q = np.einsum("psj,psjk->pjk", np.copysign(w, np.einsum("psjk,pjk->psj", Q, Q[:, 0])), Q)
        qn = np.sqrt(np.einsum("pjk,pjk->pj", q, q))
        if qn.min() < 1e-12:
            bad = qn < 1e-12
            q[bad] = Q[:, 0][bad]
            qn[bad] = 1.0
        q /= qn[..., None]
        conf = C.max(1)
        if any_empty:
            conf[empty] = Confidence.NONE
        return pos, q, conf
