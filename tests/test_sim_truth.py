"""The simulator's body streams against its ground truth: right person, right frame, within the
error model; mirrored bodies; occluded joints; lost and re-acquired bodies."""

import numpy as np
import pytest

from kinfuse.geometry import apply_transform, quat_to_matrix
from kinfuse.record.sim import PersonSpec, Waypoint, simulate
from kinfuse.record.sim.body import BodyShapes, meshes, mirrored, pose
from kinfuse.record.sim.rig import look_at
from kinfuse.record.sim.scene import Box, Room, raycaster
from kinfuse.record.sim.tracking import TrackingModel, joint_visibility
from kinfuse.record.sim.walkers import CrowdState
from kinfuse.skeleton import K4ABT32, Confidence

J = K4ABT32.n_joints
LOW, MEDIUM, NONE = Confidence.LOW, Confidence.MEDIUM, Confidence.NONE


def as_mirrored(joints):
    """The truth as a front/back confused tracker labels it: heading from the hips (z up)."""
    left = joints[K4ABT32.index("HIP_LEFT")] - joints[K4ABT32.index("HIP_RIGHT")]
    heading = np.arctan2(-left[0], left[1])
    return mirrored(joints[None], np.array([heading]))[0][0]


def reported_vs_truth(sim, model=TrackingModel()):
    """Every reported body with its truth: yields (sensor, frame k, body n, person index,
    reported world joints, true joints as labelled (mirrored when flipped), bound, flipped)."""
    for sid in sim.sensor_ids:
        T = sim.extrinsics.pose(sid)
        for k, bf in enumerate(sim.bodies(sid)):
            truth = sim.truth[k]
            for n in range(bf.n_bodies):
                who = [i for i, src in enumerate(truth.sources) if src.get(sid) == bf.ids[n]]
                assert len(who) == 1, f"{sid} frame {k}: body {bf.ids[n]} maps to {who}"
                i = who[0]
                flipped = sid in truth.flipped[i]
                true = as_mirrored(truth.positions_mm[i]) if flipped else truth.positions_mm[i]
                bound = model.bound_mm(bf.positions_mm[n][:, 2], bf.confidence[n] != MEDIUM)
                yield sid, k, n, i, apply_transform(T, bf.positions_mm[n]), true, bound, flipped


@pytest.fixture(scope="module")
def facing():
    # Frequent mirroring so that a short run surely has some.
    model = TrackingModel(flip_onset_s=0.3)
    return simulate("facing", seed=4, seconds=6, depth=False, tracking=model), model


def test_every_reported_body_is_its_true_person_within_the_error_bounds(facing):
    sim, model = facing
    rows = list(reported_vs_truth(sim, model))
    assert len(rows) > 300
    errs = np.array([np.linalg.norm(w - t, axis=1) for *_, w, t, _, _ in rows])
    bounds = np.array([b for *_, b, _ in rows])
    assert np.all(errs <= bounds)
    # Errors are real (tens of mm), not zero, and hands wobble more than the pelvis.
    assert 10 < np.median(errs) < 80
    assert np.median(errs[:, K4ABT32.index("HAND_LEFT")]) > np.median(errs[:, 0])
    # Truth lists exactly the bodies the streams report.
    for sid in sim.sensor_ids:
        for k, bf in enumerate(sim.bodies(sid)):
            listed = sorted(src[sid] for src in sim.truth[k].sources if sid in src)
            assert listed == sorted(bf.ids.tolist())


def test_flipped_bodies_match_the_mirrored_truth_and_face_away(facing):
    sim, model = facing
    rows = [r for r in reported_vs_truth(sim, model) if r[-1]]
    assert rows, "expected mirrored reports with a short flip onset"
    li, ri = K4ABT32.index("HIP_LEFT"), K4ABT32.index("HIP_RIGHT")
    for sid, k, _, i, world, true_mirrored, bound, _ in rows:
        assert np.all(np.linalg.norm(world - true_mirrored, axis=1) <= bound)
        # Left really is the person's right: closer to the mirrored truth than to the truth.
        true = sim.truth[k].positions_mm[i]
        assert (np.linalg.norm(world - true_mirrored, axis=1).mean()
                < np.linalg.norm(world - true, axis=1).mean())
        # Mirrored only while the person's back is (about) towards that sensor.
        left = true[li, :2] - true[ri, :2]
        forward = np.array([left[1], -left[0]]) / np.linalg.norm(left)
        to_sensor = sim.extrinsics.pose(sid)[:2, 3] - true[0, :2]
        assert forward @ to_sensor / np.linalg.norm(to_sensor) < 0.2


def test_orientations_are_unit_quaternions_consistent_with_the_bones(facing):
    sim, model = facing
    e, w = K4ABT32.index("ELBOW_LEFT"), K4ABT32.index("WRIST_LEFT")
    checked = 0
    for sid in sim.sensor_ids:
        R = sim.extrinsics.pose(sid)[:3, :3]
        for k, bf in enumerate(sim.bodies(sid)):
            assert np.allclose(np.linalg.norm(bf.quat_wxyz, axis=2), 1.0)
            for n in range(bf.n_bodies):
                i = next(i for i, s in enumerate(sim.truth[k].sources) if s.get(sid) == bf.ids[n])
                if sid in sim.truth[k].flipped[i]:
                    continue
                # The elbow's X axis runs along the true forearm (orientation noise ~5 degrees).
                x_world = R @ quat_to_matrix(bf.quat_wxyz[n, e])[:, 0]
                bone = sim.truth[k].positions_mm[i, w] - sim.truth[k].positions_mm[i, e]
                assert x_world @ bone / np.linalg.norm(bone) > np.cos(np.radians(40))
                checked += 1
    assert checked > 100


def test_joints_hidden_behind_a_box_are_low_and_visible_ones_medium():
    room = Room(6000, 6000, 2700, (Box((2600, 3000), (400, 1200, 850)),))
    sensor = look_at([500, 3000, 1800], [3500, 3000, 800])
    person = PersonSpec((3200, 3000), wander_s=0, start_heading_deg=180.0)
    sim = simulate("paper", seed=1, seconds=1.0, depth=False, sensors=[sensor], people=[person],
                   room=room)
    frames = [b for b in sim.bodies("sensor0") if b.n_bodies]
    assert frames, "a person standing behind a low box is still tracked"
    conf = np.concatenate([b.confidence for b in frames])
    legs = [K4ABT32.index(n) for n in ("KNEE_LEFT", "KNEE_RIGHT", "ANKLE_LEFT", "ANKLE_RIGHT",
                                       "FOOT_LEFT", "FOOT_RIGHT")]
    upper = [K4ABT32.index(n) for n in ("HEAD", "NECK", "SPINE_CHEST", "SHOULDER_LEFT",
                                        "SHOULDER_RIGHT")]
    assert np.all(conf[:, legs] == LOW)
    assert np.all(conf[:, upper] == MEDIUM)
    assert not np.any(conf == Confidence.HIGH)


def test_a_person_behind_another_is_occluded_by_them():
    shapes = BodyShapes.draw([1750.0, 1750.0], np.random.default_rng(0))
    # Both face the sensor at x = 200; B stands 1 m straight behind A.
    state = CrowdState(np.array([[2000.0, 4000.0], [3000.0, 4000.0]]), np.zeros((2, 2)),
                       np.array([np.pi, np.pi]), np.zeros(2), np.zeros(2))
    joints = pose(state, shapes)
    verts, tris = meshes(joints, state.heading_rad, shapes)
    scene = raycaster(Room(8000, 8000, 3000).mesh(), verts, tris)
    origin = np.array([200.0, 4000.0, 1600.0])
    occluded = joint_visibility(scene, origin, joints, shapes.joint_radius_mm, TrackingModel())
    core = [K4ABT32.index(n) for n in ("PELVIS", "SPINE_NAVEL", "SPINE_CHEST", "HIP_LEFT",
                                       "HIP_RIGHT", "KNEE_LEFT", "KNEE_RIGHT")]
    assert not occluded[0, K4ABT32.torso_indices].any()  # A, in front, is seen
    assert occluded[1, core].all()  # B's body is hidden by A ...
    assert occluded[1].mean() > 0.6  # ... most of it (the sensor looks down over A's shoulders)


def test_a_person_behind_another_person_is_lost_by_that_sensor():
    sensor = look_at([500, 3000, 1700], [3500, 3000, 900])
    front = PersonSpec((2000, 3000), wander_s=0, start_heading_deg=180.0)
    # The second walks in behind the first and stays there.
    back = PersonSpec((3200, 4200), route=(Waypoint(3200, 3000, float("inf")),), wander_s=0,
                      start_heading_deg=-90.0)
    sim = simulate("paper", seed=2, seconds=4.0, depth=False, sensors=[sensor],
                   people=[front, back], room=Room())
    last = sim.truth[-1]
    assert "sensor0" in last.sources[0]
    assert "sensor0" not in last.sources[1]


def test_leaving_the_view_and_coming_back_gives_a_new_body_id():
    sensor = look_at([500, 3000, 1800], [3000, 3000, 800])
    walker = PersonSpec((2500, 3000), wander_s=0, start_heading_deg=90.0, speed_mm_s=1400.0,
                        route=(Waypoint(2500, 5400, 0.5), Waypoint(2500, 3000, float("inf"))))
    sim = simulate("paper", seed=3, seconds=8.0, depth=False, sensors=[sensor],
                   people=[walker], room=Room())
    seen = [t.sources[0].get("sensor0") for t in sim.truth]
    ids = [s for s in seen if s is not None]
    assert ids[0] == 1 and ids[-1] == 2
    first_gap = seen.index(None, seen.index(1))
    assert all(s is None for s in seen[first_gap:seen.index(2)])
    assert sorted(set(ids)) == [1, 2]
