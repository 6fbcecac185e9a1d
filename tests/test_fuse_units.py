"""The fuse stages one by one: time alignment, filters, flip repair, merging, paper matching."""

from __future__ import annotations

import numpy as np
import pytest
from synthetic import rest_pose

from kinfuse.fuse.filters import BodyFilter, inside_polygon
from kinfuse.fuse.flip import FacingCheck, FlipDetector
from kinfuse.fuse.match_paper import bottleneck_assignment, match_steps
from kinfuse.fuse.merge import Merger
from kinfuse.fuse.sides import torso_facing
from kinfuse.fuse.sync import Clock, SensorTimeline, interpolate
from kinfuse.fuse.world import Group, Observations, RigPoses, member_matrix
from kinfuse.geometry import make_transform, matrix_to_quat, quat_multiply
from kinfuse.io.base import BodyStream, StreamInfo
from kinfuse.skeleton import K4ABT32, BodyFrame, Confidence

J = K4ABT32.n_joints


def _frame(t, ids, offset_mm=0.0, conf=2):
    n = len(ids)
    offset = np.broadcast_to(np.asarray(offset_mm, float), (n, 3))
    pos = np.broadcast_to(rest_pose(), (n, J, 3)) + offset[:, None, :]
    quat = np.tile([1.0, 0, 0, 0], (n, J, 1))
    return BodyFrame(t, 0, np.array(ids), pos.copy(), quat, np.full((n, J), conf, np.uint8))


class _ListStream(BodyStream):
    def __init__(self, frames, sensor="a", has_timestamps=True):
        super().__init__()
        self.info = StreamInfo("mem", "bodies_jsonl", sensor, K4ABT32,
                               has_timestamps=has_timestamps)
        self._frames = frames

    def __iter__(self):
        yield from self._frames


def _obs(pos, conf=None, sensor=None, ids=None):
    pos = np.asarray(pos, float)
    n = len(pos)
    conf = np.full((n, J), 2, np.uint8) if conf is None else conf
    return Observations(np.arange(n) if sensor is None else np.asarray(sensor),
                        np.arange(n) if ids is None else np.asarray(ids), pos,
                        np.tile([1.0, 0, 0, 0], (n, J, 1)), conf, np.zeros(n, bool))


# --- sync ---------------------------------------------------------------------------------------


def test_timeline_drops_bad_timestamps_and_snaps():
    frames = [_frame(t, [1]) for t in (0, 33_333, 33_333, 20_000, 66_666, 100_000)]
    tl = SensorTimeline(_ListStream(frames), offset_usec=1_000)
    assert tl.at(1_000).timestamp_usec == 1_000  # master = device + offset
    assert tl.at(34_333 + 500) is not None  # within snap of a frame: taken as is
    got = [tl.at(t) for t in (67_666, 101_000)]
    assert all(g is not None for g in got)
    assert (tl.duplicates, tl.out_of_order, tl.frames) == (1, 1, 4)
    assert tl.at(200_000) is None  # beyond the last frame by more than the hold time


def test_interpolate_per_body_id():
    a = _frame(0, [1, 2], offset_mm=[[0, 0, 0], [1000, 0, 0]])
    b = _frame(30_000, [2, 3], offset_mm=[[1300, 0, 0], [5000, 0, 0]])
    q = matrix_to_quat(make_transform(np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]]), [0, 0, 0])[:3, :3])
    b.quat_wxyz[:] = q
    f = interpolate(a, b, 10_000, hold_usec=25_000)
    i2 = list(f.ids).index(2)
    assert np.allclose(f.positions_mm[i2], rest_pose() + [1100, 0, 0])
    # slerp: a third of the way from identity to 90 degrees about z is 30 degrees
    assert np.allclose(f.quat_wxyz[i2, 0], [np.cos(np.pi / 12), 0, 0, np.sin(np.pi / 12)])
    assert 1 in f.ids and 3 not in f.ids  # body 1 only in the nearer frame a: kept
    far = interpolate(a, b, 20_000, hold_usec=5_000)
    assert list(far.ids) == [2]


def test_streams_without_timestamps_count_frames():
    frames = [_frame(0, [1]) for _ in range(4)]
    tl = SensorTimeline(_ListStream(frames, has_timestamps=False))
    times = [f.timestamp_usec for f in (tl.at(t) for t in (0, 33_333, 66_667, 100_000))]
    assert times == [0, 33_333, 66_667, 100_000]


def test_clock_goes_on_when_the_reference_stops_early():
    ref = SensorTimeline(_ListStream([_frame(k * 33_333, [1]) for k in range(3)]))
    other = SensorTimeline(_ListStream([_frame(k * 33_333 + 160, [1], ) for k in range(6)], "b"))
    times = []
    clock = Clock([ref, other])
    for t in clock:
        times.append(t)
        ref.at(t), other.at(t)
    assert len(times) == 6 and times[3] == 99_999
    assert clock.reference_ended_usec == 66_666


def test_clock_at_a_fixed_rate():
    a = SensorTimeline(_ListStream([_frame(k * 33_333, [1]) for k in range(30)]))
    times = []
    for t in Clock([a], rate_hz=10):
        times.append(t)
        a.at(t)
    assert times[:3] == [0, 100_000, 200_000] and len(times) == 10


# --- world and filters ---------------------------------------------------------------------------


def test_rig_poses_rotate_positions_and_orientations():
    R = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    poses = RigPoses([np.eye(4), make_transform(R, [100, 200, 300])])
    pos = np.ones((2, J, 3))
    q = np.tile(matrix_to_quat(R), (2, J, 1))
    w, qw = poses.stacked_to_world(np.array([0, 1]), pos, q)
    assert np.allclose(w[0], 1) and np.allclose(w[1], [99, 201, 301])
    assert np.allclose(qw[1], quat_multiply(matrix_to_quat(R), q[1]))


def test_rig_poses_transform_every_body_by_its_sensor():
    rng = np.random.default_rng(2)
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    R[:, 0] *= np.sign(np.linalg.det(R))  # a rotation, not a reflection
    poses = RigPoses([np.eye(4), make_transform(R, [100, -200, 3000])])
    pos = rng.normal(0, 2000, (3, J, 3))
    q = rng.normal(size=(3, J, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    w, qw = poses.stacked_to_world(np.array([1, 1, 0]), pos, q)
    # body by body: x -> R x + t, q -> q_R q (sensor 0 is the identity)
    np.testing.assert_allclose(w[:2], pos[:2] @ R.T + [100, -200, 3000], atol=1e-9)
    np.testing.assert_allclose(w[2], pos[2], atol=1e-12)
    np.testing.assert_allclose(qw[:2], quat_multiply(matrix_to_quat(R), q[:2]), atol=1e-12)
    np.testing.assert_allclose(qw[2], q[2], atol=1e-12)
    labels = poses.labels(1, 3)
    assert labels.tolist() == [1, 1, 1] and poses.labels(0, 5).tolist() == [0] * 5
    with pytest.raises(ValueError):
        labels[0] = 0  # shared between instants: read-only


@pytest.mark.parametrize("min_joints", [0, 1, 2, 5])
def test_filter_weak_bodies_by_count_of_confident_joints(min_joints):
    f = BodyFilter(K4ABT32.pelvis_index, 1, min_distance_mm=0, max_range_mm=None,
                   min_confident_joints=min_joints)
    pos = np.zeros((6, J, 3))
    pos[:, :, 2] = 2000
    conf = np.zeros((6, J), np.uint8)
    for n in range(6):
        conf[n, :n] = 1 + n % 3  # body n has n confident joints
    keep = f.keep(np.zeros(6, int), pos, pos, conf)
    expected = [n >= min_joints for n in range(6)]
    assert (keep is None and all(expected)) or keep.tolist() == expected
    # the sensor-frame pelvis alone gives the same answer
    keep2 = f.keep(np.zeros(6, int), None, pos, conf, pos[:, K4ABT32.pelvis_index])
    assert (keep2 is None and keep is None) or keep2.tolist() == keep.tolist()


def test_filter_counts_each_reason():
    f = BodyFilter(K4ABT32.pelvis_index, 2, min_distance_mm=500, max_range_mm=4000,
                   min_confident_joints=5,
                   area=np.array([[-1000, -1000], [1000, -1000], [1000, 1000], [-1000, 1000.0]]))
    pos = np.zeros((4, J, 3))
    pos[0, :, 2] = 300  # near
    pos[1, :, 2] = 5000  # far
    pos[2, :, 2] = 2000
    pos[3, :, 2] = 2000
    world = pos.copy()
    world[2, :, 0] = 3000  # outside the area
    conf = np.full((4, J), 2, np.uint8)
    keep = f.keep(np.array([0, 1, 0, 1]), pos, world, conf)
    assert keep.tolist() == [False, False, False, True]
    assert f.counts(0) == {"near": 1, "far": 0, "area": 1, "weak": 0}
    conf[3, 3:] = 0
    assert f.keep(np.array([0, 1, 0, 1]), pos, world, conf)[3] == False  # noqa: E712
    assert f.counts(1)["weak"] == 1
    assert inside_polygon(np.array([[0.0, 0], [2000, 0]]), f.area).tolist() == [True, False]


# --- flip repair ---------------------------------------------------------------------------------


def test_flip_detected_against_reference_and_relabelled():
    rest = rest_pose()
    obs = _obs([rest, rest[K4ABT32.mirror]])
    det = FlipDetector(K4ABT32)
    members = np.array([[0, 1]])
    flipped = det.detect(obs, members, rest[None], np.array([True]))
    assert flipped.tolist() == [[False, True]]
    det.relabel(obs, members[flipped])
    assert np.allclose(obs.positions_mm[1], rest) and obs.relabelled.tolist() == [False, True]


def test_flip_vote_without_reference():
    rest = rest_pose()
    conf = np.full((3, J), 2, np.uint8)
    obs = _obs([rest, rest[K4ABT32.mirror], rest + 10], conf)
    det = FlipDetector(K4ABT32)
    flipped = det.detect(obs, np.array([[0, 1, 2]]), np.zeros((1, J, 3)), np.array([False]))
    assert flipped.tolist() == [[False, True, False]]  # the odd one out
    conf2 = np.full((2, J), 2, np.uint8)
    conf2[0, :10] = 1  # the less confident of two mirror images is the one relabelled
    obs = _obs([rest[K4ABT32.mirror], rest], conf2)
    flipped = det.detect(obs, np.array([[0, 1]]), np.zeros((1, J, 3)), np.array([False]))
    assert flipped.tolist() == [[True, False]]


def test_facing_and_facing_check():
    """The paper matcher's walking check turns a person walking against their facing only when
    the face cannot veto it (no face seen), in any world."""
    rest = rest_pose()  # faces +y in a z-up world
    up = np.array([0.0, 0.0, 1.0])
    assert np.allclose(torso_facing(rest[None], up, K4ABT32), [[0, 1, 0]], atol=1e-6)
    backwards = np.array([[0.0, -1000.0, 0]])  # walking towards -y while facing +y
    faceless = rest.copy()
    faceless[K4ABT32.index("NOSE")] = rest[[K4ABT32.index("EAR_LEFT"),
                                            K4ABT32.index("EAR_RIGHT")]].mean(0)
    R = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # the same in a -y-up world
    for Rw in (np.eye(3), R):
        check = FacingCheck(K4ABT32, every=1, bad_checks=3)
        turned = [check.check(k, ["p"], (faceless @ Rw.T)[None], backwards @ Rw.T)
                  for k in range(3)]
        assert turned == [[], [], [0]]
        assert check.check(3, ["p"], (faceless @ Rw.T)[None], -backwards @ Rw.T) == []
        check = FacingCheck(K4ABT32, every=1, bad_checks=3)  # the face in front vetoes
        assert not any(check.check(k, ["p"], (rest @ Rw.T)[None], backwards @ Rw.T)
                       for k in range(6))


# --- merging -------------------------------------------------------------------------------------


def test_merge_confidence_weights_and_none_joints():
    a, b = rest_pose(), rest_pose() + [90, 0, 0]
    conf = np.full((2, J), Confidence.MEDIUM, np.uint8)
    conf[1, :] = Confidence.LOW
    conf[:, 5] = Confidence.NONE
    obs = _obs([a, b], conf)
    pos, quat, c = Merger(iterations=0).merge(obs, np.array([[0, 1]]))
    # paper: p = p_i + w_j / (w_i + w_j) (p_j - p_i) = a + 0.25 / 0.75 * 90
    assert np.allclose(pos[0, 0], a[0] + [30, 0, 0])
    assert c[0, 0] == Confidence.MEDIUM and c[0, 5] == Confidence.NONE
    assert np.allclose(pos[0, 5], a[5] + [45, 0, 0])  # every weight 0: the plain mean
    assert np.allclose(np.linalg.norm(quat, axis=-1), 1)


def test_merge_orientations_are_valid_rotations():
    R1 = np.eye(3)
    c, s = np.cos(0.4), np.sin(0.4)
    R2 = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    obs = _obs([rest_pose(), rest_pose()])
    obs.quat_wxyz[0] = matrix_to_quat(R1)
    obs.quat_wxyz[1] = -matrix_to_quat(R2)  # the same rotation with the other sign
    _, quat, _ = Merger().merge(obs, np.array([[0, 1]]))
    half = matrix_to_quat(np.array([[np.cos(0.2), -np.sin(0.2), 0], [np.sin(0.2), np.cos(0.2), 0],
                                    [0, 0, 1]]))
    assert np.allclose(np.abs(quat[0] @ half), 1, atol=1e-6)


def test_merge_downweights_an_outlier_against_the_prediction():
    ref = rest_pose()
    bad = ref.copy()
    bad[7] += [400, 0, 0]  # one wrist 40 cm off in one source
    obs = _obs([ref + 5, bad])
    pos, _, _ = Merger().merge(obs, np.array([[0, 1]]), ref[None], np.array([True]))
    plain, _, _ = Merger(iterations=0).merge(obs, np.array([[0, 1]]))
    assert np.linalg.norm(pos[0, 7] - ref[7]) < 0.5 * np.linalg.norm(plain[0, 7] - ref[7])


def _reference_merge(X, Q, C, members, weights, ref, has_ref, ref_weight, sigma_mm):
    """The merge written out joint by joint, as the module docstring states it (one iteration)."""
    P, J = len(members), X.shape[1]
    pos, quat, conf = np.zeros((P, J, 3)), np.zeros((P, J, 4)), np.zeros((P, J), int)
    for p in range(P):
        idx = [n for n in members[p] if n >= 0]
        for j in range(J):
            w0 = np.array([weights[C[n, j]] for n in idx])
            xs = np.array([X[n, j] for n in idx])
            rw = ref_weight if has_ref[p] else 0.0
            m = (w0 @ xs + rw * ref[p, j]) / max(w0.sum() + rw, 1e-12)
            w = w0 / (1 + ((xs - m) ** 2).sum(1) / sigma_mm**2)
            if w.sum() > 0:
                pos[p, j], conf[p, j] = w @ xs / w.sum(), max(C[n, j] for n in idx)
            else:
                pos[p, j], conf[p, j] = xs.mean(0), 0
            qs = np.array([Q[n, j] for n in idx])
            q = (w * np.sign(qs @ qs[0] + 1e-300)) @ qs
            quat[p, j] = q / np.linalg.norm(q) if np.linalg.norm(q) > 1e-12 else qs[0]
    return pos, quat, conf


def test_merge_kernel_agrees_with_the_merge_written_out():
    rng = np.random.default_rng(3)
    n = 9
    X = rng.normal(0, 400, (n, J, 3))
    Q = rng.normal(size=(n, J, 4))
    Q /= np.linalg.norm(Q, axis=-1, keepdims=True)
    C = rng.integers(0, 4, (n, J)).astype(np.uint8)
    C[3:5, :4] = Confidence.NONE  # a group whose first joints nobody is sure of
    obs = Observations(np.zeros(n, np.int64), np.arange(n), X, Q, C, np.zeros(n, bool))
    members = np.array([[0, 1, 2], [3, 4, -1], [5, 6, 7], [8, -1, -1]])
    ref = rng.normal(0, 400, (4, J, 3))
    has = np.array([True, False, True, False])
    weights = np.array([0.0, 0.25, 0.5, 1.0])
    got = Merger(weights).merge(obs, members, ref, has)
    want = _reference_merge(X, Q, C, members, weights, ref, has, 2.0, 80.0)
    for g, w in zip(got, want, strict=True):
        assert np.allclose(g, w, atol=1e-9)
    assert (got[2][1, :4] == Confidence.NONE).all()


def test_member_matrix_pads():
    M = member_matrix([Group("a", [0, 3]), Group("b", [1])])
    assert M.tolist() == [[0, 3], [1, -1]]


# --- the paper's matching steps ------------------------------------------------------------------


def test_paper_steps_easy_cases_and_previous_matches():
    D = np.array([[100.0, 900], [900, 150]])
    assert match_steps(D, 400, np.zeros((2, 2), bool)) == [(0, 0), (1, 1)]
    # Both bodies near both groups: the previous frame decides (step 3) ...
    D = np.array([[200.0, 250], [240, 210]])
    prev = np.array([[False, True], [True, False]])
    assert match_steps(D, 400, prev) == [(0, 1), (1, 0)]
    # ... and without it, the assignment with the smallest worst distance (step 4).
    assert match_steps(D, 400, np.zeros((2, 2), bool)) == [(0, 0), (1, 1)]


def test_bottleneck_minimises_the_worst_pair():
    D = np.array([[1.0, 2.0], [2.0, 100.0]])
    # The sum-optimal assignment (1 + 100) has a worse worst pair than (2 + 2).
    assert sorted(bottleneck_assignment(D, np.ones((2, 2), bool))) == [(0, 1), (1, 0)]


@pytest.mark.parametrize("n_bodies", [0, 1])
def test_paper_matcher_handles_tiny_frames(n_bodies):
    from kinfuse.fuse.match_paper import PaperMatcher

    m = PaperMatcher(K4ABT32, 2)
    obs = _obs(np.zeros((n_bodies, J, 3)) + 2000, sensor=[0] * n_bodies)
    groups = m.step(0, obs)
    assert len(groups) == n_bodies


def test_interpolate_same_bodies_takes_the_short_way_to_the_same_numbers():
    """Frames with the same bodies in the same order skip intersect1d and isin; the result is
    bit for bit what the general path (the same bodies listed in another order) gives."""
    rng = np.random.default_rng(4)
    for _ in range(200):
        n = int(rng.integers(1, 7))
        ids = np.sort(rng.choice(50, n, replace=False))
        a = BodyFrame(0, 0, ids, rng.normal(0, 500, (n, 32, 3)), _unit_quats(rng, n),
                      rng.integers(0, 3, (n, 32)).astype(np.uint8))
        b = BodyFrame(33_333, 1, ids.copy(), a.positions_mm + rng.normal(0, 5, (n, 32, 3)),
                      _unit_quats(rng, n), rng.integers(0, 3, (n, 32)).astype(np.uint8))
        perm = rng.permutation(n)[::-1] if n > 1 else np.arange(1)
        shuffled = BodyFrame(b.timestamp_usec, 1, b.ids[perm], b.positions_mm[perm],
                             b.quat_wxyz[perm], b.confidence[perm])
        t = int(rng.integers(1, 33_333))
        for hold in (5_000, 25_000):
            fast, general = interpolate(a, b, t, hold), interpolate(a, shuffled, t, hold)
            for name in ("ids", "positions_mm", "quat_wxyz", "confidence"):
                x, y = getattr(fast, name), getattr(general, name)
                assert x.dtype == y.dtype and np.array_equal(x, y), name


def _unit_quats(rng, n):
    q = rng.normal(size=(n, 32, 4))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)
