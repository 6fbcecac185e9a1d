"""Re-identification in the tracked matcher: bone-length descriptors and who a reappearing
person is (kinfuse.fuse.reid and TrackedMatcher's revival)."""

from __future__ import annotations

import numpy as np
from synthetic import rest_pose

from kinfuse.fuse.flip import FlipDetector
from kinfuse.fuse.match_tracked import TrackedMatcher
from kinfuse.fuse.merge import Merger
from kinfuse.fuse.pipeline import fuse_instant
from kinfuse.fuse.reid import BoneLengths, DescriptorBank
from kinfuse.fuse.world import Observations
from kinfuse.skeleton import K4ABT32, Confidence

J = K4ABT32.n_joints
FRAME = 33_333


def _person(scale: float, xy, rng, noise_mm: float = 6.0) -> np.ndarray:
    """A rest skeleton scaled about the floor, standing at xy, with joint noise."""
    return rest_pose() * scale + [xy[0], xy[1], 0.0] + rng.normal(0.0, noise_mm, (J, 3))


def _obs(bodies):
    """bodies: [(sensor, body_id, (J, 3) positions)] -> Observations sorted by sensor."""
    bodies = sorted(bodies, key=lambda b: (b[0], b[1]))
    n = len(bodies)
    pos = np.stack([b[2] for b in bodies]) if n else np.zeros((0, J, 3))
    return Observations(np.array([b[0] for b in bodies], np.int64),
                        np.array([b[1] for b in bodies], np.int64), pos,
                        np.tile([1.0, 0, 0, 0], (n, J, 1)), np.full((n, J), 2, np.uint8),
                        np.zeros(n, bool))


def _run(m: TrackedMatcher, frames):
    """Feed frames through matching, flip repair and merging; per frame the output
    {(sensor, body_id): id}."""
    flipper, merger = FlipDetector(K4ABT32), Merger()
    out = []
    for k, bodies in enumerate(frames):
        t = k * FRAME
        obs = _obs(bodies)
        groups, _, _, _ = fuse_instant(t, obs, m, flipper, merger)
        out.append({(int(obs.sensor[n]), int(obs.body_id[n])): g.id
                    for g in groups if g.output for n in g.members})
    return out


def test_bone_lengths_are_the_skeletons_and_ignore_left_right():
    bl = BoneLengths(K4ABT32)
    pose = rest_pose()[None]
    conf = np.full((1, J), Confidence.MEDIUM, np.uint8)
    L, W = bl.measure(pose, conf)
    i = K4ABT32.index
    thigh = np.linalg.norm(pose[0, i("HIP_LEFT")] - pose[0, i("KNEE_LEFT")])
    shoulders = np.linalg.norm(pose[0, i("SHOULDER_LEFT")] - pose[0, i("SHOULDER_RIGHT")])
    assert np.isclose(L, thigh).sum() == 1 and np.isclose(L, shoulders).sum() == 1
    assert W.max() == 2  # a left and a right bone measure one group
    mirrored = pose[:, K4ABT32.mirror]
    assert np.allclose(bl.measure(mirrored, conf)[0], L)
    # Bones to joints the tracker is not confident of are not measured.
    low = conf.copy()
    low[0, i("KNEE_LEFT")] = Confidence.LOW
    _, W_low = bl.measure(pose, low)
    assert W_low.sum() == W.sum() - 2  # thigh and shin on the left
    feet = [i("FOOT_LEFT"), i("HANDTIP_LEFT"), i("NOSE")]  # leaf bones are never used
    moved = pose.copy()
    moved[0, feet] += 50.0
    assert np.allclose(bl.measure(moved, conf)[0], L)


def test_descriptor_bank_tells_two_builds_apart():
    rng = np.random.default_rng(3)
    bl = BoneLengths(K4ABT32)
    bank = DescriptorBank(bl.n_groups)
    bank.append(3)
    conf = np.full((1, J), Confidence.MEDIUM, np.uint8)
    scales = [0.94, 1.0, 1.06]
    for _ in range(12):  # batches of 20 samples of each person
        poses = np.stack([_person(s, (0, 0), rng) for s in scales for _ in range(20)])
        L, W = bl.measure(poses, np.repeat(conf, len(poses), 0))
        bank.update(np.repeat(np.arange(3), 20), L, W)
    # One body's bone noise: two joints of 6 mm per axis each, about 8.5 mm along a bone.
    assert np.all((np.sqrt(bank.var) > 5.0) & (np.sqrt(bank.var) < 13.0))
    queries = np.stack([_person(s, (0, 0), rng) for s in scales])
    L, W = bl.measure(queries, np.repeat(conf, 3, 0))
    cost, n = bank.cost(np.arange(3), L, W)
    assert (n == bl.n_groups).all()
    assert (np.argmin(cost, axis=0) == [0, 1, 2]).all()
    assert cost[0, 0] < 0 < cost[2, 0]  # fits their own track better than a stranger would
    # A track with too few samples knows nothing: no opinion.
    bank.append(1)
    assert bank.cost(np.array([3]), L, W)[1].sum() == 0


def _scene(rng, hidden_frames, second_reappears_at, first_xy, second_xy):
    """A short (0.92) and a tall (1.08) person seen by sensor 0 for 3 s, hidden from everyone
    for `hidden_frames`, then reappearing with new body ids at the given places: the short one
    first, the tall one `second_reappears_at` frames later."""
    frames = [[(0, 1, _person(0.92, (0, 2500), rng)), (0, 2, _person(1.08, (1600, 2500), rng))]
              for _ in range(90)]
    frames += [[] for _ in range(hidden_frames)]
    for k in range(40):
        bodies = [(0, 11, _person(0.92, first_xy, rng))]
        if k >= second_reappears_at:
            bodies.append((0, 12, _person(1.08, second_xy, rng)))
        frames.append(bodies)
    return frames


def test_people_who_swapped_places_while_hidden_keep_their_ids():
    """Where they were last seen says the short one is the tall one; their bones say not."""
    rng = np.random.default_rng(5)
    frames = _scene(rng, 90, 10, (1600, 2500), (0, 2500))
    out = _run(TrackedMatcher(K4ABT32, 2), frames)
    short, tall = out[89][(0, 1)], out[89][(0, 2)]
    assert out[-1] == {(0, 11): short, (0, 12): tall}
    assert {i for f in out for i in f.values()} == {short, tall}  # no id was ever made up
    # By position alone (no descriptor weight), the short one takes the tall one's id.
    blind = _run(TrackedMatcher(K4ABT32, 2, reid_weight=0.0), frames)
    assert blind[-1][(0, 11)] == blind[89][(0, 2)]


def test_someone_else_in_a_lost_persons_place_is_new():
    rng = np.random.default_rng(7)
    frames = [[(0, 1, _person(0.92, (0, 2500), rng))] for _ in range(90)]
    frames += [[] for _ in range(30)]
    frames += [[(0, 5, _person(1.08, (100, 2500), rng))] for _ in range(20)]
    out = _run(TrackedMatcher(K4ABT32, 2), frames)
    assert out[-1][(0, 5)] != out[89][(0, 1)]
    # The same build back there is the same person.
    frames = frames[:120] + [[(0, 5, _person(0.92, (100, 2500), rng))] for _ in range(20)]
    out = _run(TrackedMatcher(K4ABT32, 2), frames)
    assert out[-1][(0, 5)] == out[89][(0, 1)]


def test_a_close_call_waits_for_evidence_before_showing_an_id():
    """Two people of one build, both hidden, one reappears half way between them: no id is
    shown until the matcher has decided, then the one it shows is never changed."""
    rng = np.random.default_rng(11)
    frames = [[(0, 1, _person(1.0, (0, 2500), rng)), (0, 2, _person(1.0, (1600, 2500), rng))]
              for _ in range(90)]
    frames += [[] for _ in range(60)]
    frames += [[(0, 9, _person(1.0, (800, 2500), rng))] for _ in range(30)]
    m = TrackedMatcher(K4ABT32, 2, pending_frames=8)
    out = _run(m, frames)
    shown = [k for k in range(150, 180) if (0, 9) in out[k]]
    assert shown and shown[0] > 152  # not at once, as a newcomer would be confirmed
    assert shown[0] <= 150 + 8 + 3
    ids = {out[k][(0, 9)] for k in shown}
    assert len(ids) == 1 and ids <= {out[89][(0, 1)], out[89][(0, 2)]}
