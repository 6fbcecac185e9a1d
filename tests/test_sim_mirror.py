"""A front/back confused body as real k4abt reports it: labels swapped AND the face on the
camera's side, so that the face never contradicts the mirrored torso."""

import numpy as np

from kinfuse.record.sim.body import BodyShapes, mirrored, pose
from kinfuse.record.sim.walkers import CrowdState
from kinfuse.skeleton import K4ABT32

HEAD, NOSE = K4ABT32.index("HEAD"), K4ABT32.index("NOSE")
HIP_L, HIP_R = K4ABT32.index("HIP_LEFT"), K4ABT32.index("HIP_RIGHT")


def standing(heading_rad):
    P = len(heading_rad)
    state = CrowdState(np.zeros((P, 2)), np.zeros((P, 2)), np.asarray(heading_rad, float),
                       np.zeros(P), np.zeros(P))
    return pose(state, BodyShapes.draw([1700.0] * P, np.random.default_rng(0)))


def torso_forward(joints):
    """(P, 2) facing from the labelled hips, z up: left hip minus right hip turned -90 deg."""
    left = joints[:, HIP_L, :2] - joints[:, HIP_R, :2]
    return np.stack([left[:, 1], -left[:, 0]], axis=1)


def test_mirrored_face_points_where_the_mirrored_torso_faces():
    heading = np.radians([0.0, 40.0, 135.0, 250.0])
    true = standing(heading)
    mirr, _ = mirrored(true, heading)
    nose_true = (true[:, NOSE] - true[:, HEAD])[:, :2]
    nose_mirr = (mirr[:, NOSE] - mirr[:, HEAD])[:, :2]
    # The true body: face and torso agree. The mirrored one: the torso turned round, and so is
    # the face (a label swap alone would leave the nose pointing against the torso).
    assert np.all(np.sum(nose_true * torso_forward(true), 1) > 0)
    assert np.all(np.sum(nose_mirr * torso_forward(mirr), 1) > 0)
    assert np.all(np.sum(nose_mirr * nose_true, 1) < 0)
    # Only the face moves; every other joint keeps its place under its swapped label.
    others = np.setdiff1d(np.arange(K4ABT32.n_joints),
                          [K4ABT32.index(n) for n in ("NOSE", "EYE_LEFT", "EYE_RIGHT",
                                                      "EAR_LEFT", "EAR_RIGHT")])
    np.testing.assert_allclose(mirr[:, others], true[:, K4ABT32.mirror][:, others])
