"""The scenes that reproduce the real exercise recordings of issues 9 and 10: a person exercising
in place, standing, a bystander seen by one sensor, people stepping back and turning."""

import numpy as np
import pytest

from kinfuse.record.sim import simulate
from kinfuse.record.sim.scenes import build_scene
from kinfuse.skeleton import K4ABT32, Confidence

PELVIS, HEAD = K4ABT32.index("PELVIS"), K4ABT32.index("HEAD")
HIP_L, HIP_R = K4ABT32.index("HIP_LEFT"), K4ABT32.index("HIP_RIGHT")
WRISTS = [K4ABT32.index("WRIST_LEFT"), K4ABT32.index("WRIST_RIGHT")]
FPS = 30


def principal_std_mm(points):
    return np.sqrt(np.linalg.eigvalsh(np.cov(np.asarray(points).T)))


def truth_array(sim):
    return np.array([t.positions_mm for t in sim.truth])  # (F, P, J, 3) world, z up


def facing_xy(joints):
    """(F, 2) the direction a person faces, from their hips (left hip minus right, turned)."""
    left = joints[:, HIP_L, :2] - joints[:, HIP_R, :2]
    f = np.stack([left[:, 1], -left[:, 0]], axis=1)
    return f / np.linalg.norm(f, axis=1, keepdims=True)


def along_facing_speed(joints):
    """(F-1,) pelvis velocity along the facing direction, mm/s (negative: moving backwards)."""
    v = np.diff(joints[:, PELVIS, :2], axis=0) * FPS
    return np.sum(v * facing_xy(joints)[1:], axis=1)


@pytest.fixture(scope="module")
def exercise():
    return simulate("exercise", seed=0, seconds=24, depth=False, tracking="realistic")


def test_exercise_rig_is_two_sensors_45_degrees_apart_2_to_3_m_from_the_person():
    for seed in range(3):
        setup = build_scene("exercise", np.random.default_rng(seed))
        (a, b), (person,) = setup.sensor_poses, setup.people
        home = np.asarray(person.start_xy)
        for T in (a, b):
            assert 2200 <= np.linalg.norm(T[:2, 3] - home) <= 3000
        u, v = (T[:2, 3] - home for T in (a, b))
        angle = np.degrees(np.arccos(u @ v / np.linalg.norm(u) / np.linalg.norm(v)))
        assert 35 <= angle <= 55
        assert setup.seconds == 45


def test_exercise_stays_in_place_but_the_joints_span_3d(exercise):
    pos = truth_array(exercise)[:, 0]
    # The real sets' pelvis path spread (principal std) was ~110 mm.
    spread = principal_std_mm(pos[:, PELVIS])[-1]
    assert 50 <= spread <= 180
    # All 32 joints over the set fill a volume: no direction is degenerate.
    assert principal_std_mm(pos.reshape(-1, 3))[0] > 150
    # Squats and lunges lower the hips; arm raises, curls and punches lift the wrists.
    z = pos[:, PELVIS, 2]
    assert z.max() - z.min() > 150
    wrist_over_pelvis = pos[:, WRISTS, 2] - z[:, None]
    assert np.ptp(wrist_over_pelvis) > 300


def test_exercise_steps_back_at_real_speeds_with_hips_moving_against_the_facing(exercise):
    v = along_facing_speed(truth_array(exercise)[:, 0])
    # Backwards steps at 0.4-0.6 m/s (peak), and no running.
    assert -900 < v.min() < -350
    assert np.sum(v < -300) >= 5
    assert np.abs(v).max() < 1200


def test_exercise_person_is_tracked_by_both_sensors_with_orientations(exercise):
    for sid in exercise.sensor_ids:
        frames = exercise.bodies(sid)
        seen = [f for f in frames if f.n_bodies == 1]
        assert len(seen) >= 0.95 * len(frames)
        conf = np.concatenate([f.confidence for f in seen])
        assert np.mean(conf == Confidence.MEDIUM) > 0.9
        q = np.concatenate([f.quat_wxyz for f in seen])
        assert np.allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-6)


def test_new_scenes_report_every_body_as_its_true_person_within_bounds(exercise):
    # The realistic tracker adds ghosts (bodies nobody is) and occluded joints that say MEDIUM:
    # ghosts are left out, and every joint may carry a hidden joint's drift.
    model = exercise.backend.tracking
    rows, ghosts = 0, 0
    for sid in exercise.sensor_ids:
        T = exercise.extrinsics.pose(sid)
        for k, bf in enumerate(exercise.bodies(sid)):
            truth = exercise.truth[k]
            for n in range(bf.n_bodies):
                who = [i for i, src in enumerate(truth.sources) if src.get(sid) == bf.ids[n]]
                if not who:
                    ghosts += 1
                    continue
                (i,) = who
                true = truth.positions_mm[i]
                if sid in truth.flipped[i]:
                    true = true[K4ABT32.mirror]
                world = bf.positions_mm[n] @ T[:3, :3].T + T[:3, 3]
                bound = model.bound_mm(bf.positions_mm[n][:, 2], np.ones(K4ABT32.n_joints, bool))
                assert np.all(np.linalg.norm(world - true, axis=1) <= bound)
                rows += 1
    assert rows > 1000 and ghosts < 0.02 * rows


def test_standing_is_almost_still():
    sim = simulate("standing", seed=1, seconds=12, depth=False)
    pos = truth_array(sim)[:, 0]
    spread = principal_std_mm(pos[:, PELVIS])[-1]
    assert 2 <= spread <= 35  # natural sway and weight shifts, not zero
    assert np.abs(np.diff(pos[:, PELVIS, :2], axis=0) * FPS).max() < 150  # slow drift
    for sid in sim.sensor_ids:
        assert sum(f.n_bodies == 1 for f in sim.bodies(sid)) >= 0.95 * len(sim.truth)


def test_exercise2_bystander_about_2_m_away_is_seen_by_sensor0_only():
    sim = simulate("exercise2", seed=0, seconds=8, depth=False)
    pos = truth_array(sim)
    assert pos.shape[1] == 2
    gap = np.linalg.norm(pos[:, 1, PELVIS, :2] - pos[:, 0, PELVIS, :2], axis=1)
    assert np.all((1100 <= gap) & (gap <= 3000)) and 1500 <= np.median(gap) <= 2600
    seen = {sid: [sum(sid in t.sources[p] for t in sim.truth) for p in range(2)]
            for sid in sim.sensor_ids}
    F = len(sim.truth)
    assert seen["sensor0"][0] >= 0.9 * F and seen["sensor1"][0] >= 0.9 * F
    assert seen["sensor0"][1] >= 0.8 * F
    assert seen["sensor1"][1] == 0
    for seed in range(1, 4):  # the spot exists for other rigs too
        setup = build_scene("exercise2", np.random.default_rng(seed))
        assert len(setup.people) == 2


def test_stepback_people_walk_backwards_and_turn_in_place():
    sim = simulate("stepback", seed=2, seconds=16, depth=False)
    pos = truth_array(sim)
    assert pos.shape[1] == 2
    for p in range(2):
        joints = pos[:, p]
        v = along_facing_speed(joints)
        assert -900 < v.min() < -350  # backwards, at real step-back speeds
        back = np.sum(np.clip(v, None, 0.0)) / FPS
        assert back < -600  # a real walk backwards, not a shuffle
        f = facing_xy(joints)
        assert np.degrees(np.arccos(np.clip(f @ f[0], -1, 1))).max() > 80  # turned in place
        # ... in place: the pelvis never strays far from home.
        assert np.linalg.norm(joints[:, PELVIS, :2] - joints[0, PELVIS, :2], axis=1).max() < 1400
    for sid in sim.sensor_ids:
        assert all(sum(sid in t.sources[p] for t in sim.truth) > 0.8 * len(sim.truth)
                   for p in range(2))
    one = simulate("stepback", seed=2, seconds=1, people=1, depth=False)
    assert truth_array(one).shape[1] == 1


def test_new_scenes_are_deterministic():
    a = simulate("exercise2", seed=3, seconds=2, depth=False)
    b = simulate("exercise2", seed=3, seconds=2, depth=False)
    for ca, cb in zip(a.captures, b.captures, strict=True):
        assert ca.timestamp_usec == cb.timestamp_usec
        assert np.array_equal(ca.bodies.positions_mm, cb.bodies.positions_mm)
        assert np.array_equal(ca.bodies.quat_wxyz, cb.bodies.quat_wxyz)
    assert np.array_equal(truth_array(a), truth_array(b))
