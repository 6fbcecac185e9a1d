"""Limb chains for the merge: the joints of a limb share each source's weight.

A body tracker fits one skeleton per body, so within one sensor a limb keeps its length even
where a joint is uncertain; per-joint weights mix one sensor's knee with another's ankle in
other proportions, and the merged shin stretches and shrinks with the confidences (issue 10: the
fused right shin varied more than either sensor's in 8 of 9 real sets, up to 2x; where the
master's ankle was LOW the fused shin was 348 mm while the sensors saw 407 and 389). Giving
every joint of a limb chain the same source weights (the smallest of the chain's per-joint
weights: a limb is as trustworthy as its least confident joint) merges whole limbs, so the
fused limb length stays between the sources' lengths, and a LOW joint from one sensor lowers
that sensor's whole limb instead of pulling the confident limb off its length.
"""

from __future__ import annotations

import numpy as np

from kinfuse.skeleton import JointSet

# Per side: the limb joints whose bones must keep their length (the hand tips and thumbs, often
# LOW while the wrist is fine, stay per joint so they do not lower the forearm).
_CHAINS = {
    "k4abt32": (("KNEE", "ANKLE", "FOOT"), ("ELBOW", "WRIST", "HAND")),
    "kinect_v2_25": (("Knee", "Ankle", "Foot"), ("Elbow", "Wrist", "Hand")),
}
_CACHE: dict[str, list[np.ndarray]] = {}


def limb_chains(joint_set: JointSet) -> list[np.ndarray]:
    """Joint index arrays of the limb chains (left and right legs and forearms) of a joint set
    (empty for joint sets it does not know)."""
    known = _CACHE.get(joint_set.name)
    if known is not None:
        return known
    names = set(joint_set.joint_names)
    caps = "KNEE_LEFT" in names
    chains = []
    for chain in _CHAINS["k4abt32" if caps else "kinect_v2_25"]:
        for side in (("_LEFT", "_RIGHT") if caps else ("Left", "Right")):
            idx = [joint_set.index(j + side) for j in chain if j + side in names]
            if len(idx) >= 2:
                chains.append(np.array(idx, np.int64))
    _CACHE[joint_set.name] = chains
    return chains


def share_chain_weights(w: np.ndarray, chains: list[np.ndarray]) -> np.ndarray:
    """w (P, S, J): per-joint weights of each group's S sources -> the same with every chain's
    joints given, per source, the chain's smallest weight (in place, returned). A group where
    that leaves nobody any weight on a chain (every source has a NONE joint in it) keeps its
    per-joint weights there: a limb seen in pieces is better merged per joint than not at all."""
    for c in chains:
        part = w[..., c]
        shared = np.repeat(part.min(-1, keepdims=True), len(c), axis=-1)
        some = shared.sum(1, keepdims=True) > 0  # (P, 1, len(c))
        w[..., c] = np.where(some, shared, part)
    return w
