"""Up from the extrinsics or the people, and left/right evidence without a world axis."""

from __future__ import annotations

import numpy as np
import pytest
from synthetic import rest_pose

from kinfuse.fuse.sides import face_torso_cos, facing_sensor_cos, torso_facing
from kinfuse.fuse.up import UpDirection, up_from_world
from kinfuse.geometry import make_transform
from kinfuse.skeleton import K4ABT32

J = K4ABT32.n_joints


def _rotation(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


# Worlds the same people can be expressed in: z up (floor), and a camera frame (y down) tilted.
WORLDS = {"floor": np.eye(4),
          "camera": make_transform(_rotation([1, 0, 0], np.pi / 2 + 0.3) @ _rotation([0, 0, 1], 0.8),
                                   [100.0, 1500.0, -300.0])}


def _people(n=4, seed=0):
    """People in a z-up world, each turned to its own heading (radians)."""
    rng = np.random.default_rng(seed)
    base = rest_pose()
    headings = rng.uniform(-np.pi, np.pi, n)
    pos = np.stack([base @ _rotation([0, 0, 1], h).T + [rng.uniform(-2000, 2000),
                                                          rng.uniform(-2000, 2000), 0]
                    for h in headings])
    return pos, headings


def test_up_from_world_text():
    assert np.allclose(up_from_world({"up": "+z"}), [0, 0, 1])
    assert np.allclose(up_from_world({"up": "z"}), [0, 0, 1])
    assert np.allclose(up_from_world({"up": "-y"}), [0, -1, 0])
    assert up_from_world({"frame": "sensor"}) is None and up_from_world(None) is None


@pytest.mark.parametrize("world", list(WORLDS))
def test_up_is_estimated_from_the_people(world):
    T = WORLDS[world]
    pos, _ = _people(30)
    pos = pos @ T[:3, :3].T + T[:3, 3]
    up = UpDirection(K4ABT32, settle_bodies=20)
    conf = np.full((len(pos), J), 2, np.uint8)
    up.update(pos[:10], conf[:10])
    assert not up.settled
    up.update(pos[10:], conf[10:])
    assert up.settled
    assert np.degrees(np.arccos(up.vector @ T[:3, 2])) < 3.0  # the world's true up


def test_the_stated_up_is_kept():
    up = UpDirection(K4ABT32, known=np.array([0, -2.0, 0]))
    assert up.settled and np.allclose(up.vector, [0, -1, 0])
    pos, _ = _people(3)
    up.update(pos, np.full((3, J), 2, np.uint8))
    assert np.allclose(up.vector, [0, -1, 0])


@pytest.mark.parametrize("world", list(WORLDS))
def test_facing_and_face_evidence_in_any_world(world):
    """Whatever the world's axes: the torso faces the person's heading; a left/right label swap
    turns the torso round but not the face, so face and torso disagree; sensors in front see
    the body facing them."""
    T = WORLDS[world]
    R = T[:3, :3]
    pos, headings = _people(6, seed=2)
    world_pos = pos @ R.T + T[:3, 3]
    up = R[:, 2]
    conf = np.full((len(pos), J), 2, np.uint8)
    # the rest pose faces +y: turned by h about z it faces (-sin h, cos h)
    heading = np.stack([-np.sin(headings), np.cos(headings), np.zeros_like(headings)], 1) @ R.T
    f = torso_facing(world_pos, up, K4ABT32)
    assert np.allclose((f * heading).sum(1), 1.0, atol=0.02)
    assert (face_torso_cos(world_pos, conf, up, K4ABT32) > 0.9).all()
    swapped = world_pos[:, K4ABT32.mirror]
    assert (face_torso_cos(swapped, conf, up, K4ABT32) < -0.9).all()
    pelvis = world_pos[:, K4ABT32.pelvis_index]
    in_front = pelvis + 2500 * heading + 800 * up
    assert (facing_sensor_cos(world_pos, in_front, up, K4ABT32) > 0.9).all()
    assert (facing_sensor_cos(swapped, in_front, up, K4ABT32) < -0.9).all()


def test_no_face_joints_no_face_evidence():
    pos, _ = _people(2)
    conf = np.full((2, J), 2, np.uint8)
    conf[:, K4ABT32.index("NOSE")] = 0
    assert np.isnan(face_torso_cos(pos, conf, np.array([0, 0, 1.0]), K4ABT32)).all()
