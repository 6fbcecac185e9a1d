"""Joint sets, confidence levels and the BodyFrame container."""

from __future__ import annotations

import numpy as np
import pytest

from kinfuse.errors import FormatError
from kinfuse.skeleton import (
    DEFAULT_WEIGHTS,
    JOINT_SETS,
    K4ABT32,
    KINECT_V2_25,
    BodyFrame,
    Confidence,
    joint_set,
)

# k4abt_joint_id_t order and the parent table of the Azure Kinect body tracking docs.
K4ABT_PARENTS = {
    "PELVIS": None, "SPINE_NAVEL": "PELVIS", "SPINE_CHEST": "SPINE_NAVEL", "NECK": "SPINE_CHEST",
    "CLAVICLE_LEFT": "SPINE_CHEST", "SHOULDER_LEFT": "CLAVICLE_LEFT",
    "ELBOW_LEFT": "SHOULDER_LEFT", "WRIST_LEFT": "ELBOW_LEFT", "HAND_LEFT": "WRIST_LEFT",
    "HANDTIP_LEFT": "HAND_LEFT", "THUMB_LEFT": "WRIST_LEFT", "CLAVICLE_RIGHT": "SPINE_CHEST",
    "SHOULDER_RIGHT": "CLAVICLE_RIGHT", "ELBOW_RIGHT": "SHOULDER_RIGHT",
    "WRIST_RIGHT": "ELBOW_RIGHT", "HAND_RIGHT": "WRIST_RIGHT", "HANDTIP_RIGHT": "HAND_RIGHT",
    "THUMB_RIGHT": "WRIST_RIGHT", "HIP_LEFT": "PELVIS", "KNEE_LEFT": "HIP_LEFT",
    "ANKLE_LEFT": "KNEE_LEFT", "FOOT_LEFT": "ANKLE_LEFT", "HIP_RIGHT": "PELVIS",
    "KNEE_RIGHT": "HIP_RIGHT", "ANKLE_RIGHT": "KNEE_RIGHT", "FOOT_RIGHT": "ANKLE_RIGHT",
    "HEAD": "NECK", "NOSE": "HEAD", "EYE_LEFT": "HEAD", "EAR_LEFT": "HEAD", "EYE_RIGHT": "HEAD",
    "EAR_RIGHT": "HEAD",
}
# Kinect v2 JointType order, which NTU RGB+D uses (its joints 1..25).
KINECT_V2_ORDER = [
    "SpineBase", "SpineMid", "Neck", "Head", "ShoulderLeft", "ElbowLeft", "WristLeft", "HandLeft",
    "ShoulderRight", "ElbowRight", "WristRight", "HandRight", "HipLeft", "KneeLeft", "AnkleLeft",
    "FootLeft", "HipRight", "KneeRight", "AnkleRight", "FootRight", "SpineShoulder",
    "HandTipLeft", "ThumbLeft", "HandTipRight", "ThumbRight",
]


def test_k4abt32_order_and_parents():
    assert K4ABT32.n_joints == 32
    assert list(K4ABT32.joint_names) == list(K4ABT_PARENTS)
    assert K4ABT32.index("PELVIS") == 0 and K4ABT32.index("EAR_RIGHT") == 31
    for i, name in enumerate(K4ABT32.joint_names):
        parent = K4ABT_PARENTS[name]
        assert K4ABT32.parents[i] == (-1 if parent is None else K4ABT32.index(parent)), name
    assert K4ABT32.pelvis_index == 0


def test_kinect_v2_25_order():
    assert list(KINECT_V2_25.joint_names) == KINECT_V2_ORDER
    assert KINECT_V2_25.pelvis_index == 0
    names = KINECT_V2_25.joint_names
    assert names[KINECT_V2_25.parents[names.index("Neck")]] == "SpineShoulder"
    assert names[KINECT_V2_25.parents[names.index("SpineShoulder")]] == "SpineMid"


@pytest.mark.parametrize("js", list(JOINT_SETS.values()), ids=list(JOINT_SETS))
def test_parents_form_a_tree(js):
    roots = np.flatnonzero(js.parents < 0)
    assert list(roots) == [js.pelvis_index]
    for j in range(js.n_joints):  # every joint reaches the root without revisiting a joint
        seen, k = set(), j
        while k >= 0:
            assert k not in seen, f"cycle through {js.joint_names[k]}"
            seen.add(k)
            k = js.parents[k]
    assert js.bones.shape == (js.n_joints - 1, 2)
    assert set(js.bones[:, 1]) == set(range(js.n_joints)) - {js.pelvis_index}


@pytest.mark.parametrize("js", list(JOINT_SETS.values()), ids=list(JOINT_SETS))
def test_mirror_is_an_involution_swapping_left_and_right(js):
    m = js.mirror
    np.testing.assert_array_equal(m[m], np.arange(js.n_joints))
    for i, name in enumerate(js.joint_names):
        other = js.joint_names[m[i]]
        low = name.lower()
        if "left" in low:
            assert other.lower() == low.replace("left", "right")
        elif "right" in low:
            assert other.lower() == low.replace("right", "left")
        else:
            assert m[i] == i, name
    # mirroring keeps the tree: the mirror of a joint's parent is the parent of its mirror
    has_parent = js.parents >= 0
    np.testing.assert_array_equal(m[js.parents[has_parent]], js.parents[m[has_parent]])


def test_torso_joints_are_known_and_symmetric():
    for js in JOINT_SETS.values():
        torso = js.torso_indices
        assert len(torso) == 8 and len(set(torso.tolist())) == 8
        assert set(js.mirror[torso].tolist()) == set(torso.tolist())


def test_confidence_levels_and_weights():
    assert [int(c) for c in Confidence] == [0, 1, 2, 3]
    assert [c.name for c in Confidence] == ["NONE", "LOW", "MEDIUM", "HIGH"]
    np.testing.assert_array_equal(DEFAULT_WEIGHTS, [0.0, 0.25, 0.5, 1.0])
    conf = np.array([[0, 1, 2, 3]], np.uint8)
    np.testing.assert_array_equal(DEFAULT_WEIGHTS[conf], [[0, 0.25, 0.5, 1.0]])


def test_joint_set_lookup():
    assert joint_set("k4abt32") is K4ABT32
    with pytest.raises(FormatError, match="x.jsonl:line 1: unknown joint set 'coco'"):
        joint_set("coco", "x.jsonl", "line 1")


def test_body_frame_arrays():
    empty = BodyFrame.empty(32, timestamp_usec=5, frame_id=2)
    assert empty.n_bodies == 0
    assert empty.positions_mm.shape == (0, 32, 3) and empty.quat_wxyz.shape == (0, 32, 4)
    assert empty.confidence.dtype == np.uint8 and empty.ids.dtype == np.int64
    rng = np.random.default_rng(0)
    f = BodyFrame(1, 1, np.array([4, 9, 11]), rng.normal(size=(3, 32, 3)),
                  rng.normal(size=(3, 32, 4)), np.full((3, 32), 2, np.uint8))
    sub = f.select(f.ids > 5)
    np.testing.assert_array_equal(sub.ids, [9, 11])
    np.testing.assert_array_equal(sub.positions_mm, f.positions_mm[1:])
    assert sub.timestamp_usec == 1 and sub.confidence.shape == (2, 32)
