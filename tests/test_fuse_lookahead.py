"""File output's bounded look-ahead: a person's labelling that later evidence turns is turned
for the frames since it was a guess, within the horizon; frames past it are written as they
were."""

from __future__ import annotations

import numpy as np
import pytest
from synthetic import rest_pose

from kinfuse.fuse.lookahead import Revision, RevisionBuffer
from kinfuse.io.fused import FusedFrame
from kinfuse.skeleton import K4ABT32

J = K4ABT32.n_joints
FRAME = 33_333
HIP_LEFT = K4ABT32.index("HIP_LEFT")
PELVIS = K4ABT32.pelvis_index
FACE = [K4ABT32.index(n) for n in ("NOSE", "EYE_LEFT", "EYE_RIGHT")]


def _frame(k: int, ids=(1, 2)) -> FusedFrame:
    P = len(ids)
    pos = np.stack([rest_pose() + [1000.0 * i, 0.0, 0.0] for i in range(P)])
    conf = np.tile(np.arange(J, dtype=np.uint8) % 3, (P, 1))
    quat = np.tile(np.arange(J, dtype=float)[:, None] * [1.0, 0, 0, 0] + [0, 1.0, 0, 0], (P, 1, 1))
    return FusedFrame(k * FRAME, np.array(ids, np.int64), pos, quat, conf,
                      [[("s0", 7, False), ("s1", 3, True)] for _ in ids],
                      np.zeros(P, bool), np.ones(P, bool))


def test_a_revision_relabels_that_person_in_the_frames_it_covers_only():
    buf = RevisionBuffer(10 * FRAME, K4ABT32.mirror)
    for k in range(6):
        assert buf.push(_frame(k), None) == []
    buf.revise([Revision(1, 2 * FRAME, 4 * FRAME)])
    held = [f for f, _ in buf.drain()]
    plain = _frame(0)
    for k, f in enumerate(held):
        hit = 2 <= k <= 4
        want = plain.positions_mm[0][K4ABT32.mirror] if hit else plain.positions_mm[0]
        np.testing.assert_array_equal(f.positions_mm[0], want)
        np.testing.assert_array_equal(f.positions_mm[1], plain.positions_mm[1])  # someone else
        want_q = plain.quat_wxyz[0][K4ABT32.mirror] if hit else plain.quat_wxyz[0]
        np.testing.assert_array_equal(f.quat_wxyz[0], want_q)
        want_c = plain.confidence[0][K4ABT32.mirror] if hit else plain.confidence[0]
        np.testing.assert_array_equal(f.confidence[0], want_c)
        assert f.sources[0] == ([("s0", 7, True), ("s1", 3, False)] if hit
                                else [("s0", 7, False), ("s1", 3, True)])
        assert f.sources[1] == [("s0", 7, False), ("s1", 3, True)]
    assert buf.revised_person_frames == 3
    assert buf.relabelled_delta == 0  # one source relabelled before and after


def test_frames_past_the_horizon_are_written_as_they_were():
    buf = RevisionBuffer(3 * FRAME, K4ABT32.mirror)
    out = []
    for k in range(10):
        out += [f for f, _ in buf.push(_frame(k, ids=(1,)), None)]
    assert [f.timestamp_usec // FRAME for f in out] == list(range(6))
    buf.revise([Revision(1, 0, 9 * FRAME)])  # reaches back further than the buffer holds
    rest = [f for f, _ in buf.drain()]
    assert [f.timestamp_usec // FRAME for f in rest] == [6, 7, 8, 9]
    plain = _frame(0, ids=(1,))
    for f in out:
        np.testing.assert_array_equal(f.positions_mm[0], plain.positions_mm[0])
    for f in rest:
        np.testing.assert_array_equal(f.positions_mm[0], plain.positions_mm[0][K4ABT32.mirror])
        assert f.relabelled[0]  # s0 relabelled now (s1 no longer)
    assert buf.revised_person_frames == 4


def _body(xy, heading_rad, rng, mirrored=False) -> np.ndarray:
    """The rest skeleton at xy facing (-sin, cos) of heading, jittered; mirrored as a tracker
    that took the back for the front reports it: labels swapped and the face put on the back
    of the head (face and torso agree: the face cannot tell)."""
    pose = rest_pose() + rng.normal(0.0, 5.0, (J, 3))
    if mirrored:
        pose = pose[K4ABT32.mirror]
        head = pose[K4ABT32.index("HEAD")]
        pose[FACE, :2] = 2 * head[:2] - pose[FACE, :2]
    c, s = np.cos(heading_rad), np.sin(heading_rad)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return pose @ R.T + [xy[0], xy[1], 0.0]


def _write(tmp_path, frames, poses):
    """frames: per frame {sensor: (body_id, (J, 3) world)} -> body stream files in each
    sensor's frame."""
    from kinfuse.geometry import apply_transform, invert_transform
    from kinfuse.io.bodies_jsonl import BodiesJsonlWriter
    from kinfuse.skeleton import BodyFrame

    paths = []
    for s, pose in enumerate(poses):
        path = tmp_path / f"s{s}.bodies.jsonl"
        to_sensor = invert_transform(pose)
        with BodiesJsonlWriter(path, f"s{s}") as w:
            for k, bodies in enumerate(frames):
                if s in bodies:
                    body_id, world = bodies[s]
                    b = apply_transform(to_sensor, world)[None]
                    w.write(BodyFrame(k * FRAME + 160 * s, k, np.array([body_id]), b,
                                      np.tile([1.0, 0, 0, 0], (1, J, 1)),
                                      np.full((1, J), 2, np.uint8)))
                else:
                    w.write(BodyFrame(k * FRAME + 160 * s, k, np.zeros(0, np.int64),
                                      np.zeros((0, J, 3)), np.zeros((0, J, 4)),
                                      np.zeros((0, J), np.uint8)))
        paths.append(path)
    return paths


def _left_of_facing(path, heading_rad):
    """Per output frame, how far the fused left hip is on the person's left (mm; < 0:
    mirrored)."""
    from kinfuse.io.fused import FusedReader

    left = np.array([-np.cos(heading_rad), -np.sin(heading_rad), 0.0])
    with FusedReader(path) as r:
        return [float((f.positions_mm[0, HIP_LEFT] - f.positions_mm[0, PELVIS]) @ left)
                for f in r if f.n_people]


def test_a_newcomer_seen_front_and_back_is_right_from_the_first_frame(tmp_path):
    """Two sensors face each other; a person appears between them facing sensor 1. Sensor 0
    sees the back and reports a mirror image (face and all): the two bodies are mirror images
    of each other, each facing its own sensor, so nothing at first says which is right, and the
    newcomer's labelling is a guess. Then sensor 1 loses them and sensor 0 reports them right,
    its new body facing away from it: a back reported as a back is right (the segment rule).
    The file output turns the guess for every frame since the person appeared, as far as the
    look-ahead reaches; followed input (written at once) keeps the guess where it was made."""
    from kinfuse.fuse import fuse_streams
    from kinfuse.io.extrinsics import Extrinsics

    poses = [np.eye(4), np.eye(4)]
    poses[0][:3, 3] = [0.0, 0.0, 1500.0]
    poses[1][:3, 3] = [0.0, 4500.0, 1500.0]
    heading = 0.0  # facing +y: sensor 1
    xy = (0.0, 2200.0)
    right_fails = 0
    for seed in range(6):
        rng = np.random.default_rng(seed)
        frames = []
        for k in range(70):
            if k < 40:
                frames.append({0: (1, _body(xy, heading, rng, mirrored=True)),
                               1: (1, _body(xy, heading, rng))})
            else:  # sensor 0's tracker starts a new track, right this time
                frames.append({0: (9, _body(xy, heading, rng))})
        paths = _write(tmp_path, frames, poses)
        out = tmp_path / "fused.jsonl"
        summary = fuse_streams(paths, Extrinsics(dict(zip(("s0", "s1"), poses, strict=True))),
                               out)
        left = _left_of_facing(out, heading)
        assert len(left) > 60
        assert all(x > 0 for x in left), (seed, left)
        at_once = tmp_path / "at_once.jsonl"
        fuse_streams(paths, Extrinsics(dict(zip(("s0", "s1"), poses, strict=True))), at_once,
                     lookahead_s=0)
        early = _left_of_facing(at_once, heading)[:30]
        right_fails += any(x < 0 for x in early)
        if any(x < 0 for x in early):
            assert summary.revised_person_frames >= 30
    # The first guess is the less confident body's relabelling: a coin toss here, so some
    # seeds must have needed the revision (else this test shows nothing).
    assert right_fails >= 1
    # --follow writes every frame at once too
    followed = tmp_path / "followed.jsonl"
    fuse_streams(paths, Extrinsics(dict(zip(("s0", "s1"), poses, strict=True))), followed,
                 follow=True, follow_timeout_s=0.05)
    assert followed.read_bytes() == at_once.read_bytes()


def test_the_lookahead_is_checked(tmp_path):
    from kinfuse.errors import UsageError
    from kinfuse.fuse import fuse_streams
    from kinfuse.io.extrinsics import Extrinsics

    rng = np.random.default_rng(0)
    paths = _write(tmp_path, [{0: (1, _body((0, 2000), 0.0, rng))}], [np.eye(4)])
    for bad in (-1.0, float("nan"), 1e9):
        with pytest.raises(UsageError, match="--lookahead"):
            fuse_streams(paths, Extrinsics({"s0": np.eye(4)}), tmp_path / "f.jsonl",
                         lookahead_s=bad)

