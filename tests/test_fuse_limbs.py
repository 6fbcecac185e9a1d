"""Limb lengths in the merge: each fused limb bone as long as the sensors (and the person's past) say."""

from __future__ import annotations

import numpy as np
import pytest

from kinfuse.fuse.limbs import hold_limb_lengths, limb_chains
from kinfuse.skeleton import K4ABT32, KINECT_V2_25


def test_chains_of_both_joint_sets():
    names = [[K4ABT32.joint_names[j] for j in c] for c in limb_chains(K4ABT32)]
    assert ["KNEE_LEFT", "ANKLE_LEFT", "FOOT_LEFT"] in names
    assert ["ELBOW_RIGHT", "WRIST_RIGHT", "HAND_RIGHT"] in names and len(names) == 4
    v2 = [[KINECT_V2_25.joint_names[j] for j in c] for c in limb_chains(KINECT_V2_25)]
    assert ["KneeLeft", "AnkleLeft", "FootLeft"] in v2 and len(v2) == 4


def test_bones_get_the_members_weighted_length_along_the_merged_direction():
    """Two members see a shin 400 and 380 mm long at different angles: the per-joint mean is a
    chord, shorter than both; held, it is 390 mm (equal weights), 386.7 with the first
    member's ankle at half weight (its shin counts with its less confident end), along the
    merged direction; the knee stays where it merged, the foot bone is held the same way."""
    chains = limb_chains(K4ABT32)
    J = K4ABT32.n_joints
    knee, ankle, foot = (K4ABT32.index(n) for n in ("KNEE_LEFT", "ANKLE_LEFT", "FOOT_LEFT"))
    Xm = np.zeros((1, 2, J, 3))
    Xm[0, :, foot] = [0, 100, 0]
    for s, (length, a) in enumerate(((400.0, 0.3), (380.0, -0.3))):
        Xm[0, s, ankle] = length * np.array([0, np.sin(a), -np.cos(a)])
        Xm[0, s, foot] = Xm[0, s, ankle] + [0, 100, 0]
    for w_ankle0, expect in ((0.5, 390.0), (0.25, (0.25 * 400 + 0.5 * 380) / 0.75)):
        w = np.full((1, 2, J), 0.5)
        w[0, 0, ankle] = w_ankle0
        pos = (w[..., None] * Xm).sum(1) / w.sum(1)[..., None]
        chord = np.linalg.norm(pos[0, ankle] - pos[0, knee])
        before = pos.copy()
        held = hold_limb_lengths(pos, Xm, w, chains)
        shin = held[0, ankle] - held[0, knee]
        assert chord < 380 and np.linalg.norm(shin) == pytest.approx(expect)
        u = before[0, ankle] - before[0, knee]
        assert np.allclose(shin / np.linalg.norm(shin), u / np.linalg.norm(u))
        f, f0 = held[0, foot] - held[0, ankle], before[0, foot] - before[0, ankle]
        assert np.linalg.norm(f) == pytest.approx(100.0)  # the next bone: held the same way
        assert np.allclose(f / 100.0, f0 / np.linalg.norm(f0))
        assert np.allclose(held[0, knee], before[0, knee])  # the knee stays where it merged


def _merge_shins(chains, frames=300, seed=0):
    """Two sensors, each reporting a near-rigid shin (407 and 389 mm, as in issue 10's real
    set) of a leg swinging from the hip. Sensor 0 cannot see the ankle half of the time: it
    reports it LOW and guesses the whole leg swung differently (its own skeleton stays
    consistent, the two sensors disagree on the pose). Returns the fused shin lengths and each
    sensor's."""
    from synthetic import rest_pose

    from kinfuse.fuse.merge import Merger
    from kinfuse.fuse.world import Observations

    rng = np.random.default_rng(seed)
    J = K4ABT32.n_joints
    hip, knee, ankle = (K4ABT32.index(n) for n in ("HIP_RIGHT", "KNEE_RIGHT", "ANKLE_RIGHT"))
    merger = Merger(chains=chains)
    fused, own = [], [[], []]
    prev = None  # the person's previous fused skeleton, the merge's reference as in fuse
    for k in range(frames):
        angle = 0.5 * np.sin(k / 15.0)
        hidden = rng.random() < 0.5
        pos, conf = [], []
        for s, length in enumerate((407.0, 389.0)):
            p = rest_pose() + rng.normal(0, 3.0, (J, 3))
            a = angle + rng.normal(0, 0.03) + (0.5 if s == 0 and hidden else 0.0)
            down = np.array([0.0, np.sin(a), -np.cos(a)])
            p[knee] = p[hip] + 430.0 * down
            p[ankle] = p[knee] + (length + rng.normal(0, 4.0)) * down
            c = np.full(J, 2, np.uint8)
            if s == 0 and hidden:
                c[ankle] = 1
            pos.append(p)
            conf.append(c)
            own[s].append(np.linalg.norm(p[ankle] - p[knee]))
        obs = Observations(np.array([0, 1]), np.array([1, 1]), np.stack(pos),
                           np.tile([1.0, 0, 0, 0], (2, J, 1)), np.stack(conf), np.zeros(2, bool))
        ref = prev if prev is not None else np.zeros((1, J, 3))
        out, _, _ = merger.merge(obs, np.array([[0, 1]]), ref, np.array([prev is not None]))
        prev = out
        fused.append(np.linalg.norm(out[0, ankle] - out[0, knee]))
    return np.array(fused), np.array(own)


def test_held_limbs_are_steadier_than_the_sensors():
    """Per joint, the merge mixes the sensors' disagreeing legs in proportions that change with
    sensor 0's ankle confidence: the fused shin varies more than either sensor's (issue 10's
    real defect). Held, it varies less than the steadier sensor's (issue 10's bar: <= 1.1x)."""
    per_joint, own = _merge_shins(None)
    held, _ = _merge_shins(limb_chains(K4ABT32))
    steadier = own.std(1).min()
    assert per_joint.std() > 1.2 * steadier  # the defect, reproduced
    assert held.std() <= 1.1 * steadier
    assert 389.0 - 5 < held.mean() < 407.0 + 5  # between the sensors' lengths


@pytest.mark.parametrize("unweighed", [False, True])
def test_all_chains_at_once_are_the_chain_by_chain_hold(unweighed):
    """The batched forms (every bone at once where the chains have one length, else step by
    step) give the bone-by-bone reference's skeletons, to rounding."""
    from kinfuse.fuse.limbs import _hold_chain_by_chain

    rng = np.random.default_rng(5)
    chains = limb_chains(K4ABT32)
    P, S, J = 5, 2, K4ABT32.n_joints
    Xm = rng.normal(size=(P, S, J, 3)) * 300
    w = rng.uniform(0.1, 1.0, size=(P, S, J))
    if unweighed:  # a bone nobody weighs keeps the merge
        w[:, :, chains[1][1]] = 0.0
    pos = (w[..., None] * Xm).sum(1) / np.maximum(w.sum(1), 1e-9)[..., None]
    ref = pos + rng.normal(size=pos.shape) * 20
    has = np.array([True, False, True, True, False])
    got = hold_limb_lengths(pos.copy(), Xm, w, chains, ref, has)
    want = _hold_chain_by_chain(pos.copy(), Xm, w, chains, ref, has, 0.8)
    assert np.allclose(got, want, rtol=0, atol=1e-9) and not np.allclose(got, pos)
