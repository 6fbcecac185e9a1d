"""Label segments: where a sensor's body track's labelling began decides what facing away says."""

from __future__ import annotations

import numpy as np
from synthetic import rest_pose

from kinfuse.fuse.segments import LabelSegments
from kinfuse.skeleton import K4ABT32

J = K4ABT32.n_joints
FRAME = 33_333
CONF = np.full((1, J), 2, np.uint8)


def _pose(xy, heading_rad=0.0, mirrored=False, rng=None):
    pose = rest_pose() if rng is None else rest_pose() + rng.normal(0.0, 5.0, (J, 3))
    if mirrored:
        pose = pose[K4ABT32.mirror]
    c, s = np.cos(heading_rad), np.sin(heading_rad)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return (pose @ R.T + [xy[0], xy[1], 0.0])[None]


def _feed(seg, frames, key=(0, 1), start=0):
    """frames: [(pose (1, J, 3), away_now)] one a frame; returns what update says each frame."""
    return [bool(seg.update((start + k) * FRAME, [key], pose, CONF, np.array([away]))[0])
            for k, (pose, away) in enumerate(frames)]


def test_a_track_born_facing_away_stays_right_while_the_person_turns():
    rng = np.random.default_rng(0)
    seg = LabelSegments(K4ABT32)
    turn = [(_pose((0, 2000), np.radians(5.0 * k), rng=rng), k < 18) for k in range(40)]
    assert all(_feed(seg, turn))  # born facing away: right, whichever way it faces later
    assert seg.began == 1 and seg.swaps == 0


def test_a_track_born_facing_its_sensor_says_nothing_when_it_later_faces_away():
    rng = np.random.default_rng(1)
    seg = LabelSegments(K4ABT32)
    turn = [(_pose((0, 2000), np.radians(5.0 * k), mirrored=True, rng=rng), k >= 20)
            for k in range(40)]
    assert not any(_feed(seg, turn))


def test_own_label_swap_is_a_fresh_guess_and_a_jump_is_not():
    rng = np.random.default_rng(2)
    seg = LabelSegments(K4ABT32)
    frames = [(_pose((0, 2000), mirrored=True, rng=rng), False) for _ in range(10)]
    frames += [(_pose((0, 2000), rng=rng), True) for _ in range(10)]  # the labels swap back
    said = _feed(seg, frames)
    assert not any(said[:10]) and all(said[10:]) and seg.swaps == 1
    # the same body id jumps 400 mm (passed to someone else where people cross): whatever it
    # faces now, its labelling is the one it had before, not a fresh guess
    seg = LabelSegments(K4ABT32)
    frames = [(_pose((0, 2000), mirrored=True, rng=rng), False) for _ in range(10)]
    frames += [(_pose((400, 2000), rng=rng), True) for _ in range(10)]
    assert not any(_feed(seg, frames))
    # after a gap nothing is known either; a new id is a fresh guess
    seg = LabelSegments(K4ABT32)
    _feed(seg, [(_pose((0, 2000), rng=rng), False)] * 3)
    assert not any(_feed(seg, [(_pose((0, 2000), rng=rng), True)] * 3, start=20))
    assert all(_feed(seg, [(_pose((0, 2000), rng=rng), True)] * 3, key=(0, 2), start=23))


def test_a_swap_half_seen_ends_the_evidence():
    """A frame whose labels fit the frame before neither as reported nor mirrored (a swap
    seen through a few confident joints) carries nothing over: whatever the body faced where
    its segment began, it proves nothing from then on."""
    rng = np.random.default_rng(3)
    seg = LabelSegments(K4ABT32)
    assert all(_feed(seg, [(_pose((0, 2000), rng=rng), True)] * 5))
    pose = _pose((0, 2000), rng=rng)
    half = 0.5 * (pose + pose[:, K4ABT32.mirror])  # every lateral joint halfway to its partner
    said = _feed(seg, [(half, True)] + [(half, True)] * 3, start=5)
    assert said == [False] * 4
