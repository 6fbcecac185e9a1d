"""Limb lengths in the merge: each fused limb bone as long as the sensors say it is.

A body tracker fits one skeleton per body, so within one sensor a limb keeps its length even
where a joint is uncertain; a per-joint merge mixes one sensor's knee with another's ankle, in
proportions that change with the confidences, and averages limbs the sensors see at different
angles (a chord is shorter than the arc): the merged shin stretches and shrinks (issue 10: the
fused right shin varied more than either sensor's in 8 of 9 real sets, up to 2x; where the
master's ankle was LOW the fused shin was 348 mm while the sensors saw 407 and 389).
`hold_limb_lengths` keeps the merged joints' directions and sets each chain bone's length to the
weighted mean of the members' own lengths of it, a member counting with its less confident end,
carried over frames (bones are rigid): the fused limb is steadier than the sensors' limbs, and a
LOW joint from one sensor cannot pull a confident limb off its length. Merging whole chains with
shared weights instead was measured too: it still averages chords (a shin seen at two angles
comes out short), and lost on every simulated scene (shin std 0.73-0.95x of the steadier sensor
against 0.46-0.80x here; bench_fuse).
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


HOLD = 0.8  # share of a bone's length carried over from the person's previous skeleton


def _plan(chains: list[np.ndarray]):
    """Index arrays for hold_limb_lengths: every chain bone's parent and child joints, and per
    step down the chains (chains of one length side by side) the bones, their parents, children
    and the joints below. None when chains share joints (then they are done one after another)."""
    if chains is _LAST[0]:  # the merger's own list, every instant
        return _LAST[1]
    key = tuple(tuple(c.tolist()) for c in chains)
    plan = _PLANS.get(key)
    _LAST[:] = [chains, plan]
    if plan is not None or key in _PLANS:
        return plan
    joints = [j for c in key for j in c]
    if len(set(joints)) != len(joints):
        _PLANS[key] = None
        _LAST[:] = [chains, None]
        return None
    parents, children, steps = [], [], []
    for n in sorted({len(c) for c in key}):
        group = np.array([c for c in key if len(c) == n], np.int64)  # (chains, n)
        for k in range(n - 1):
            bones = np.arange(len(parents), len(parents) + len(group))
            parents += group[:, k].tolist()
            children += group[:, k + 1].tolist()
            steps.append((bones, group[:, k], group[:, k + 1], group[:, k + 2:]))
    # every chain of one length: all bones at once (hold_limb_lengths' closed form)
    same = len({len(c) for c in key}) == 1
    roots = np.array([c[0] for c in key], np.int64) if same else None
    plan = (np.array(parents, np.int64), np.array(children, np.int64), steps, roots)
    _PLANS[key] = plan
    _LAST[:] = [chains, plan]
    return plan


_PLANS: dict[tuple, tuple | None] = {}
_LAST: list = [None, None]  # the chains last asked for and their plan
_sum = np.add.reduce  # what .sum() runs, without its Python wrapper (called every instant)
_any = np.logical_or.reduce


def hold_limb_lengths(pos: np.ndarray, Xm: np.ndarray, w: np.ndarray, chains: list[np.ndarray],
                      ref: np.ndarray | None = None, has_ref: np.ndarray | None = None,
                      hold: float = HOLD) -> np.ndarray:
    """Merged skeletons pos (P, J, 3) with each chain bone (parent -> child, down the chain) set
    to the weighted mean of the members' own lengths of that bone, along the merged direction
    (in place, returned). Xm (P, S, J, 3): the members' joints; w (P, S, J): their weights
    (0 for padding). A member's length counts with the smaller of its two joints' weights (a
    LOW ankle makes that sensor's shin count less); bones nobody weighs keep the merge.

    Bones are rigid: where the person's previous skeleton ref (P, J, 3) exists (has_ref), the
    length is `hold` of its length and 1 - hold of this instant's (an exponential mean over
    frames, so one instant's confidences cannot make the limb jump)."""
    plan = _plan(chains)
    if plan is None:
        return _hold_chain_by_chain(pos, Xm, w, chains, ref, has_ref, hold)
    # Every bone of every chain at once (the lengths need only the members), then the joints:
    # all at once for chains of one length, else one step down the chains at a time (a child
    # moves with its parent). The lengths' sums over members add them in the order
    # _hold_chain_by_chain does (the same bits); the joints agree with it to rounding.
    A, B, steps, roots = plan
    if Xm.shape[1] < 8:
        # Few members: numpy adds them in order on either axis, so the lengths can be taken on
        # the members' own layout (no transposed copies), the same bits.
        D = Xm.take(B, 2)
        D -= Xm.take(A, 2)  # (P, S, bones, 3)
        own = np.sqrt(_sum(np.square(D), -1))  # (P, S, bones)
        wl = np.minimum(w.take(A, 2), w.take(B, 2))
        den = _sum(wl, 1)  # (P, bones)
        wl *= own
        num = _sum(wl, 1)
    else:
        Xt = Xm.transpose(0, 2, 1, 3)  # (P, J, S, 3)
        wt = w.transpose(0, 2, 1)
        own = np.sqrt(np.square(Xt.take(B, 1) - Xt.take(A, 1)).sum(-1))  # (P, bones, S)
        wl = np.minimum(wt.take(A, 1), wt.take(B, 1))
        den = wl.sum(-1)  # (P, bones)
        num = (wl * own).sum(-1)
    ok = den > 0
    some = _any(ok, 0)  # bones nobody weighs keep the merge
    length = num / np.where(ok, den, 1.0)
    if ref is not None and has_ref is not None and has_ref.any():
        before = np.sqrt(_sum(np.square(ref.take(B, 1) - ref.take(A, 1)), -1))
        held = has_ref[:, None] & (before > 1.0)
        mixed = hold * before + (1.0 - hold) * length
        length = mixed if np.count_nonzero(held) == held.size else np.where(held, mixed, length)
    every = some.all()
    if every and roots is not None:
        # Each joint down a chain is its parent (moved) plus its bone along the merged
        # direction: the bones' vectors at once, then summed down the chains from the root.
        # (The same as stepping down one bone at a time, where the joints below follow their
        # parent, to rounding: a joint's bone direction is taken before its parent moved.)
        D = pos.take(B, 1)
        D -= pos.take(A, 1)  # (P, bones, 3), bones step by step down the chains
        n = np.sqrt(_sum(D * D, -1))
        okb = ok & (n > 1e-6)
        if np.count_nonzero(okb) == okb.size:
            D *= (length / n)[..., None]
        else:
            D *= np.where(okb, length / np.where(okb, n, 1.0), 1.0)[..., None]
        P, C = len(pos), len(roots)
        D = D.reshape(P, -1, C, 3)  # (P, steps, chains, 3)
        D[:, 0] += pos.take(roots, 1)
        pos[:, B] = np.add.accumulate(D, 1).reshape(P, -1, 3)  # cumsum, without its wrapper
        return pos
    carry = None  # the next step's parents and children, moved already (a chain of three)
    for bones, a, b, below in steps:
        if not every and not some[bones].all():
            keep = some[bones]
            if not keep.any():
                continue
            bones, a, b, below = bones[keep], a[keep], b[keep], below[keep]
        if carry is None:
            pa, pb = pos.take(a, 1), pos.take(b, 1)  # (P, chains, 3)
        else:
            pa, pb = carry
            carry = None
        d = pb - pa
        n = np.sqrt(_sum(d * d, -1))
        okb = ok.take(bones, 1) & (n > 1e-6)
        if np.count_nonzero(okb) == okb.size:
            scale = length.take(bones, 1) / n
        else:
            scale = np.where(okb, length.take(bones, 1) / np.where(okb, n, 1.0), 1.0)
        moved = d * scale[..., None]
        moved += pa
        pos[:, b] = moved
        if below.shape[1] == 1 and every:
            # The joint below follows (the next bone keeps its merged direction); it is the next
            # step's child (steps of one chain length follow each other), which sets it.
            follow = pos.take(below[:, 0], 1)
            follow += moved - pb
            carry = moved, follow
        elif below.shape[1]:  # the joints below follow
            pos[:, below] += (moved - pb)[:, :, None]
    return pos


def _hold_chain_by_chain(pos, Xm, w, chains, ref, has_ref, hold):
    """hold_limb_lengths one bone at a time (chains that share joints)."""
    for c in chains:
        for a, b in zip(c[:-1].tolist(), c[1:].tolist(), strict=True):
            own = np.sqrt(np.square(Xm[:, :, b] - Xm[:, :, a]).sum(-1))  # (P, S)
            wl = np.minimum(w[:, :, a], w[:, :, b])
            den = wl.sum(1)
            ok = den > 0
            if not ok.any():
                continue
            length = (wl * own).sum(1) / np.where(ok, den, 1.0)
            if ref is not None and has_ref is not None and has_ref.any():
                before = np.sqrt(np.square(ref[:, b] - ref[:, a]).sum(-1))
                length = np.where(has_ref & (before > 1.0),
                                  hold * before + (1.0 - hold) * length, length)
            d = pos[:, b] - pos[:, a]
            n = np.sqrt(np.square(d).sum(-1))
            ok &= n > 1e-6
            scale = np.where(ok, length / np.where(ok, n, 1.0), 1.0)
            moved = pos[:, a] + d * scale[:, None]
            shift = moved - pos[:, b]
            pos[:, b] = moved
            # the joints below follow (the chain's next bone keeps its merged direction)
            for below in c[c.tolist().index(b) + 1:].tolist():
                pos[:, below] += shift
    return pos
