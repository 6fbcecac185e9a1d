"""Left/right labelling of people the tracked matcher has little history of: bodies seen from
behind are trusted, and new or revived people are turned around when they walk backwards."""

from __future__ import annotations

import numpy as np
from synthetic import rest_pose

from kinfuse.fuse.flip import FlipDetector, seen_from_behind
from kinfuse.fuse.match_tracked import TrackedMatcher
from kinfuse.fuse.merge import Merger
from kinfuse.fuse.pipeline import fuse_instant
from kinfuse.fuse.world import Observations
from kinfuse.skeleton import K4ABT32

J = K4ABT32.n_joints
FRAME = 33_333
HIP_LEFT = K4ABT32.index("HIP_LEFT")


def _body(xy, rng, mirrored=False) -> np.ndarray:
    """The rest skeleton (facing +y) at xy, jittered; mirrored: left and right labels swapped."""
    pose = rest_pose() + [xy[0], xy[1], 0.0] + rng.normal(0.0, 5.0, (J, 3))
    return pose[K4ABT32.mirror] if mirrored else pose


def _run(m: TrackedMatcher, frames):
    """frames: per frame [(sensor, body_id, (J, 3))]; returns per frame the fused skeletons
    {id: (J, 3)} of the output people, after flip repair and merging."""
    flipper, merger = FlipDetector(K4ABT32), Merger()
    out = []
    for k, bodies in enumerate(frames):
        t = k * FRAME
        n = len(bodies)
        obs = Observations(np.array([b[0] for b in bodies], np.int64),
                           np.array([b[1] for b in bodies], np.int64),
                           np.stack([b[2] for b in bodies]) if n else np.zeros((0, J, 3)),
                           np.tile([1.0, 0, 0, 0], (n, J, 1)), np.full((n, J), 2, np.uint8),
                           np.zeros(n, bool))
        groups, pos, _, _ = fuse_instant(t, obs, m, flipper, merger)
        out.append({g.id: pos[i] for i, g in enumerate(groups) if g.output})
    return out


def _left_hip_x(frame_out) -> float:
    (pos,) = frame_out.values()
    return float(pos[HIP_LEFT, 0] - pos[K4ABT32.pelvis_index, 0])


def test_seen_from_behind_is_about_the_labelling_and_the_sensor():
    rng = np.random.default_rng(1)
    body = _body((0, 2000), rng)[None]  # facing +y
    behind, front = np.array([[0.0, 0.0]]), np.array([[0.0, 4000.0]])
    assert seen_from_behind(body, behind, K4ABT32).tolist() == [True]
    assert seen_from_behind(body, front, K4ABT32).tolist() == [False]
    # A mirror image of someone seen from behind faces the sensor: not trusted.
    mirrored = body[:, K4ABT32.mirror]
    assert seen_from_behind(mirrored, behind, K4ABT32).tolist() == [False]
    side = np.array([[3000.0, 2000.0]])
    assert seen_from_behind(body, side, K4ABT32).tolist() == [False]


def test_a_track_started_mirrored_follows_a_body_seen_from_behind():
    """Sensor 0 stands behind a person who stands still; their first 20 frames come mirrored
    (the track takes that labelling), then correct. Without the sensor's pose the repair keeps
    relabelling the correct body to fit the track; with it, the track is turned instead."""
    rng = np.random.default_rng(2)
    frames = [[(0, 1, _body((0, 2000), rng, mirrored=k < 20))] for k in range(60)]
    sensor = np.eye(4)
    sensor[:3, 3] = [0.0, 0.0, 2500.0]  # behind them (they face +y)
    blind = _run(TrackedMatcher(K4ABT32, 1), frames)
    aware = _run(TrackedMatcher(K4ABT32, 1, sensor_to_world=[sensor]), frames)
    # Truth: the left hip is at -x. Mirrored output has it at +x.
    assert _left_hip_x(blind[10]) > 0 and _left_hip_x(aware[10]) > 0  # nobody can know yet
    assert _left_hip_x(blind[-1]) > 0  # stuck mirrored
    assert all(_left_hip_x(f) < 0 for f in aware[21:])


def test_a_new_person_labelled_backwards_is_turned_once_they_walk():
    """A new person, seen by one sensor mirrored all along, strolls along +y (they face +y,
    360 mm/s, slower than a long-known person's facing check needs): the fused skeleton faces
    backwards, so the track is turned around and the repair relabels."""
    rng = np.random.default_rng(3)
    frames = [[(0, 1, _body((0, 1500 + 12.0 * k), rng, mirrored=True))] for k in range(60)]
    out = _run(TrackedMatcher(K4ABT32, 1), frames)
    assert _left_hip_x(out[3]) > 0  # as reported
    turned = [k for k in range(3, 60) if _left_hip_x(out[k]) < 0]
    assert turned and turned[0] < 30 and turned == list(range(turned[0], 60))
    # Walking the way they face, nothing is turned.
    ahead = [[(0, 1, _body((0, 1500 + 12.0 * k), rng))] for k in range(60)]
    assert all(_left_hip_x(f) < 0 for f in _run(TrackedMatcher(K4ABT32, 1), ahead)[3:])


def test_two_sensors_disagreeing_about_a_newcomer_the_mirror_image_faces_its_sensor():
    """Both sensors see a newcomer from behind; sensor 0 reports them mirrored (facing it),
    sensor 1 as they are (facing away from it). Only sensor 0's body can be the mirror image."""
    rng = np.random.default_rng(4)
    poses = []
    for x in (0.0, 1500.0):
        T = np.eye(4)
        T[:3, 3] = [x, 0.0, 2500.0]  # both behind the person, who faces +y
        poses.append(T)
    frames = [[(s, 1 + s, _body((500, 2500), rng, mirrored=s == 0)) for s in (0, 1)]
              for _ in range(10)]
    out = _run(TrackedMatcher(K4ABT32, 2, sensor_to_world=poses), frames)
    assert any(out) and all(_left_hip_x(f) < 0 for f in out if f)
    # Without the poses the vote can only guess (here: wrongly, the less confident body ties).
    blind = _run(TrackedMatcher(K4ABT32, 2), frames)
    assert all(_left_hip_x(f) > 0 for f in blind if f)


def test_fuse_gives_the_tracked_matcher_the_sensor_poses(tmp_path):
    """The first scenario above through files and fuse_streams: the extrinsics reach the
    matcher, so the track started mirrored is turned once the body is reported right."""
    from kinfuse.fuse import fuse_streams
    from kinfuse.io.bodies_jsonl import BodiesJsonlWriter
    from kinfuse.io.extrinsics import Extrinsics
    from kinfuse.io.fused import FusedReader
    from kinfuse.skeleton import BodyFrame

    rng = np.random.default_rng(2)
    sensor = np.eye(4)
    sensor[:3, 3] = [0.0, 0.0, 2500.0]
    path = tmp_path / "s0.bodies.jsonl"
    with BodiesJsonlWriter(path, "s0") as w:
        for k in range(60):
            body = _body((0, 2000), rng, mirrored=k < 20) - sensor[:3, 3]  # in the sensor frame
            w.write(BodyFrame(k * FRAME, k, np.array([1]), body[None],
                              np.tile([1.0, 0, 0, 0], (1, J, 1)), np.full((1, J), 2, np.uint8)))
    out = tmp_path / "fused.jsonl"
    fuse_streams([path], Extrinsics({"s0": sensor}), out)
    with FusedReader(out) as r:
        frames = [f for f in r if f.n_people]
    left = [f.positions_mm[0, HIP_LEFT, 0] - f.positions_mm[0, K4ABT32.pelvis_index, 0]
            for f in frames]
    assert len(left) > 30 and all(x < 0 for x in left[-30:])
