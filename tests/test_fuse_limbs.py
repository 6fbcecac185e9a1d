"""Limb chains: the joints of a limb share each source's weight in the merge."""

from __future__ import annotations

import numpy as np

from kinfuse.fuse.limbs import limb_chains, share_chain_weights
from kinfuse.skeleton import K4ABT32, KINECT_V2_25


def test_chains_of_both_joint_sets():
    names = [[K4ABT32.joint_names[j] for j in c] for c in limb_chains(K4ABT32)]
    assert ["KNEE_LEFT", "ANKLE_LEFT", "FOOT_LEFT"] in names
    assert ["ELBOW_RIGHT", "WRIST_RIGHT", "HAND_RIGHT"] in names and len(names) == 4
    v2 = [[KINECT_V2_25.joint_names[j] for j in c] for c in limb_chains(KINECT_V2_25)]
    assert ["KneeLeft", "AnkleLeft", "FootLeft"] in v2 and len(v2) == 4


def test_a_low_joint_lowers_its_sources_whole_limb():
    chains = limb_chains(K4ABT32)
    knee, ankle, foot = (K4ABT32.index(n) for n in ("KNEE_LEFT", "ANKLE_LEFT", "FOOT_LEFT"))
    w = np.full((1, 2, K4ABT32.n_joints), 0.5)
    w[0, 0, ankle] = 0.25  # source 0's ankle is LOW
    out = share_chain_weights(w.copy(), chains)
    assert out[0, 0, knee] == out[0, 0, ankle] == out[0, 0, foot] == 0.25
    assert (out[0, 1, [knee, ankle, foot]] == 0.5).all()
    assert out[0, 0, K4ABT32.index("KNEE_RIGHT")] == 0.5  # other limbs untouched


def test_a_limb_nobody_sees_whole_keeps_per_joint_weights():
    chains = limb_chains(K4ABT32)
    knee, ankle, foot = (K4ABT32.index(n) for n in ("KNEE_LEFT", "ANKLE_LEFT", "FOOT_LEFT"))
    w = np.full((1, 2, K4ABT32.n_joints), 0.5)
    w[0, 0, foot] = 0.0
    w[0, 1, ankle] = 0.0
    out = share_chain_weights(w.copy(), chains)
    assert np.array_equal(out[0, :, [knee, ankle, foot]], w[0, :, [knee, ankle, foot]])
