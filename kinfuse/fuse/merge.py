"""Merging: one skeleton per group from its members, every group of a frame at once.

Per joint, the confidence-weighted average of the paper generalised to N sources (weights per
Confidence level, default NONE 0, LOW 0.25, MEDIUM 0.5, HIGH 1). A source joint far from the
consensus (the weighted mean of the sources and the person's predicted skeleton) is
down-weighted by a Cauchy factor 1 / (1 + (r / sigma)^2), so one bad joint cannot drag
the merge. Orientations are sign-aligned weighted quaternion means (always a valid rotation).
Joints where every weight is 0 keep confidence NONE (their position is the plain mean).
With `observed_noise` (the default; off for --paper-exact) each member's recent changes (its
positions less their mean over the last few frames) are weighed by its observed jitter there
(kinfuse.fuse.noise: real sensors are not equally noisy at one confidence), so a much noisier
sensor cannot make the fused joint jitter more than the steadier one's (issue 20).
Limb chains (knee-ankle-foot, elbow-wrist-hand) then keep the sensors' bone lengths: each bone
along its merged direction, as long as the members' weighted mean length of it, so a LOW ankle
from one sensor cannot pull the fused shin off its length (kinfuse.fuse.limbs).

Plain numpy over every group, source and joint of the instant at once: a few dozen array calls
per instant whatever the number of people.
"""

from __future__ import annotations

import numpy as np

from kinfuse.errors import UsageError
from kinfuse.fuse.limbs import hold_limb_lengths
from kinfuse.fuse.noise import JitterTable
from kinfuse.fuse.world import Observations
from kinfuse.skeleton import DEFAULT_WEIGHTS


class Merger:
    def __init__(self, weights=None, sigma_mm: float = 80.0, ref_weight: float = 2.0,
                 iterations: int = 1, chains: list[np.ndarray] | None = None,
                 observed_noise: bool = True):
        w = DEFAULT_WEIGHTS if weights is None else np.asarray(weights, dtype=float)
        if w.shape != (4,) or (w < 0).any():
            raise UsageError("merge weights must be 4 non-negative numbers for NONE, LOW, MEDIUM, HIGH")
        self.weights = w
        self.sigma_mm = sigma_mm
        self.ref_weight = ref_weight
        self.iterations = iterations
        self._inv_sigma2 = 1.0 / sigma_mm**2
        # Limb chains (kinfuse.fuse.limbs) whose joints share each source's weight; None: per
        # joint, as the paper does.
        self.chains = chains or None
        # Each sensor's observed jitter per body and joint scales its weights (kinfuse.fuse.
        # noise: real sensors are not equally noisy at one confidence); off: the paper's weights.
        self.noise = None
        self.observed_noise = observed_noise

    def merge(self, obs: Observations, members: np.ndarray, ref_mm: np.ndarray | None = None,
              has_ref: np.ndarray | None = None):
        """members (P, S) padded with -1 on the right -> positions (P, J, 3), quat_wxyz
        (P, J, 4), confidence (P, J) uint8. ref_mm (P, J, 3): each person's predicted skeleton,
        part of the consensus where has_ref (P,)."""
        P, J = len(members), obs.positions_mm.shape[1]
        rows = None
        if self.observed_noise:  # every instant's bodies, merged alone or not
            if self.noise is None:
                self.noise = JitterTable(J)
            rows = self.noise.observe(obs.sensor, obs.body_id, obs.positions_mm,
                                      obs.confidence, obs.relabelled)
        if members.shape[1] == 1:
            idx = members[:, 0]
            return obs.positions_mm[idx], obs.quat_wxyz[idx], obs.confidence[idx]
        if has_ref is None:
            ref_mm, has_ref = np.zeros((P, J, 3)), np.zeros(P, bool)
        factors = high = None
        if rows is not None:
            factors = self.noise.factors(rows, members)
            if factors is not None:
                high = self.noise.high(rows, members, obs.positions_mm)
        return merge_groups(obs.positions_mm, obs.quat_wxyz, obs.confidence, members,
                            self.weights, ref_mm, has_ref, self.ref_weight, self._inv_sigma2,
                            self.iterations, self.chains, factors, high)


def merge_groups(X, Q, C, members, weights, ref, has_ref, ref_weight, inv_sigma2, iterations,
                 chains=None, factors=None, high=None):
    """The merged skeleton of each group members[p] (indices into X (N, J, 3), Q (N, J, 4),
    C (N, J) uint8; padded with -1 on the right): positions (P, J, 3), orientations (P, J, 4),
    confidences (P, J).

    Per joint: weights[C] of each member, down-weighted by 1 / (1 + r^2 inv_sigma2) with r the
    distance to the consensus (the weighted mean of the members and, where has_ref[p], ref[p]
    with weight ref_weight), `iterations` times; position = weighted mean (the plain mean, with
    confidence NONE, where every weight is 0); orientation = the weighted mean of the
    quaternions sign-aligned to the first member's, normalised (the first member's if that
    vanishes); confidence = the members' highest. With `factors` (P, S, J) and `high` (P, S, J,
    3) (kinfuse.fuse.noise), the members' recent changes `high` are weighed by weights x factors
    instead (the position moves by their weighted difference), and so are the limb lengths.
    With `chains`, each chain bone then gets the members' weighted mean length along its
    merged direction (kinfuse.fuse.limbs)."""
    # Small arrays: every numpy call costs about a microsecond whatever its size, so the steps
    # below are written to make few calls (take, not fancy indexing; sums over the last axis
    # as products with ones, which numpy does faster than .sum(-1)).
    if _min(members, None) < 0:  # padding points at the group's first member, with no weight
        valid = members >= 0
        idx = np.where(valid, members, members[:, :1])
        Cm = C.take(idx, 0)
        w0 = weights.take(Cm) * valid[..., None]
    else:
        valid, idx = None, members
        Cm = C.take(idx, 0)
        w0 = weights.take(Cm)  # (P, S, J)
    Xm = X.take(idx, 0)  # (P, S, J, 3)
    w = w0
    if iterations:
        rw = (ref_weight * has_ref)[:, None]  # (P, 1)
        rref = rw[..., None] * ref
        for _ in range(iterations):
            den = _sum(w, 1)
            den += rw
            m = _sum(w[..., None] * Xm, 1)
            m += rref
            m /= np.maximum(den, 1e-12)[..., None]
            r = Xm - m[:, None]
            r *= r
            r2 = r @ _ONES3  # squared distances to the consensus (P, S, J)
            r2 *= inv_sigma2
            r2 += 1.0
            w = w0 / r2
    wn = _sum(w, 1)  # (P, J)
    pos = _sum(w[..., None] * Xm, 1)
    conf = _max(Cm, 1)  # padding repeats a member: the same highest
    if _min(wn, None) > 0.0:
        pos /= wn[..., None]
    else:  # nobody confident: the plain mean, and say so
        some = wn > 0.0
        n = members.shape[1] if valid is None else valid.sum(1)[:, None, None]
        mean = (Xm.sum(1) if valid is None else (valid[..., None, None] * Xm).sum(1)) / n
        pos = np.where(some[..., None], pos / np.where(some, wn, 1.0)[..., None], mean)
        conf[~some] = 0
    if factors is not None:
        # Each member's observed steadiness (kinfuse.fuse.noise) weighs what changed over the
        # last few frames (`high`: the members' positions less their low-passed ones), the
        # confidence weights the rest: a sensor's jitter says how much its frame-to-frame
        # changes are noise, not how far off it is (body and joint biases, tens of mm in
        # k4abt, are no smaller for the steadier sensor). The members' shared motion in `high`
        # cancels (the two sets of weights each sum to 1).
        wj = w * factors
        dw = wj / np.maximum(_sum(wj, 1), 1e-12)[:, None]
        dw -= w / np.maximum(wn, 1e-12)[:, None]
        pos = pos + _sum(dw[..., None] * high, 1)
        w = wj  # limb lengths vary as the sensors jitter: the steadier one's count more
    if chains:
        pos = hold_limb_lengths(pos, Xm, w, chains, ref, has_ref)
    Qm = Q.take(idx, 0)  # (P, S, J, 4)
    # sign-aligned to the first member's (q and -q are one rotation); -0.0 counts as aligned
    dot = (Qm * Qm[:, :1]) @ _ONES4
    dot += 0.0
    a = _sum(np.copysign(w, dot)[..., None] * Qm, 1)
    norm = np.sqrt((a * a) @ _ONES4)
    if _min(norm, None) < 1e-12:
        tiny = norm < 1e-12
        a[tiny] = Qm[:, 0][tiny]
        norm[tiny] = 1.0
    a /= norm[..., None]
    return pos, a, conf


_ONES3, _ONES4 = np.ones(3), np.ones(4)
# .sum(), .max() and .min() without their Python wrappers (called every instant)
_sum, _max, _min = np.add.reduce, np.maximum.reduce, np.minimum.reduce
