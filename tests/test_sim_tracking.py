"""The realistic body tracking effects (TrackingModel.realistic): persistent flips, occluded joints
still MEDIUM, id swaps, ghosts, tracker restarts, joint orientation scatter. Each is checked
against the same seed with the effect off, so a test fails when the effect is missing."""

import numpy as np

from kinfuse.geometry import quat_to_matrix
from kinfuse.record.sim import PersonSpec, Waypoint, simulate
from kinfuse.record.sim.rig import look_at
from kinfuse.record.sim.scene import Room
from kinfuse.record.sim.tracking import TrackingModel
from kinfuse.skeleton import K4ABT32, Confidence

HIP_L, HIP_R = K4ABT32.index("HIP_LEFT"), K4ABT32.index("HIP_RIGHT")


def tracks(sim, sid):
    """body id -> [(frame k, person index, flipped)] for one sensor, from the truth."""
    out: dict[int, list] = {}
    for k, t in enumerate(sim.truth):
        for i, src in enumerate(t.sources):
            if sid in src:
                out.setdefault(src[sid], []).append((k, i, sid in t.flipped[i]))
    return out


def facing_cos(sim, sid, k, i):
    p = sim.truth[k].positions_mm[i]
    left = p[HIP_L, :2] - p[HIP_R, :2]
    f = np.array([left[1], -left[0]]) / np.linalg.norm(left)
    to = sim.extrinsics.pose(sid)[:2, 3] - p[0, :2]
    return f @ to / np.linalg.norm(to)


def test_scenes_use_the_basic_model_unless_asked_for_the_realistic_one():
    assert simulate("exercise", seconds=0.1, depth=False).backend.tracking == TrackingModel()
    assert simulate("facing", seconds=0.1, depth=False).backend.tracking == TrackingModel()
    assert simulate("facing", seconds=0.1, depth=False, tracking="realistic").backend.tracking \
        == TrackingModel.realistic()


def test_a_persistent_flip_lasts_the_whole_track_even_facing_the_sensor():
    model = TrackingModel.realistic(flip_onset_s=0.5, flip_persist=1.0,
                                    flip_release_s=float("inf"), restarts_per_min=0.0,
                                    swap_chance=0.0)
    sim = simulate("stepback", seed=2, seconds=14, depth=False, tracking=model)
    flipped_facing = 0
    n_flipped_tracks = 0
    for sid in sim.sensor_ids:
        for rows in tracks(sim, sid).values():
            flags = [f for _, _, f in rows]
            if not any(flags):
                continue
            n_flipped_tracks += 1
            start = flags.index(True)
            assert all(flags[start:]), "a persistent flip ended before its track"
            flipped_facing += sum(facing_cos(sim, sid, k, i) > 0.7 for k, i, f in rows[start:])
    assert n_flipped_tracks >= 1
    assert flipped_facing > 30  # still mirrored after turning back to face the sensor
    # The basic model's flips end when the person faces the sensor again.
    basic = simulate("stepback", seed=2, seconds=14, depth=False,
                     tracking=TrackingModel(flip_onset_s=0.5))
    for sid in basic.sensor_ids:
        for rows in tracks(basic, sid).values():
            assert not any(f and facing_cos(basic, sid, k, i) > 0.1 for k, i, f in rows)


def test_a_sticky_flip_is_released_after_facing_the_sensor_long_enough():
    model = TrackingModel.realistic(flip_onset_s=0.5, flip_persist=1.0, flip_release_s=1.0,
                                    restarts_per_min=0.0, swap_chance=0.0)
    sim = simulate("stepback", seed=2, seconds=14, depth=False, tracking=model)
    for sid in sim.sensor_ids:
        for rows in tracks(sim, sid).values():
            run = 0
            for k, i, f in rows:
                run = run + 1 if facing_cos(sim, sid, k, i) > 0.75 else 0
                assert not (f and run > 40), "still mirrored after facing the sensor 1.3 s"


def test_occluded_joints_often_still_say_medium_and_drift_like_hidden_ones():
    kw = dict(seed=0, seconds=6, depth=False)
    basic = simulate("crowd", tracking=TrackingModel(), **kw)
    real = simulate("crowd", tracking=TrackingModel(occluded_medium=0.6), **kw)
    low_basic, now_medium, vis_basic, still_medium = 0, 0, 0, 0
    for sid in basic.sensor_ids:
        for a, b in zip(basic.bodies(sid), real.bodies(sid), strict=True):
            assert np.array_equal(a.positions_mm, b.positions_mm)  # same bodies, same errors
            low = a.confidence == Confidence.LOW
            low_basic += low.sum()
            now_medium += (b.confidence[low] == Confidence.MEDIUM).sum()
            med = a.confidence == Confidence.MEDIUM
            vis_basic += med.sum()
            still_medium += (b.confidence[med] == Confidence.MEDIUM).sum()
    assert low_basic > 500
    assert 0.45 < now_medium / low_basic < 0.75
    assert still_medium == vis_basic  # visible joints stay MEDIUM


def _crossing(model, seed=1):
    sensor = look_at([300, 3000, 1800], [3000, 3000, 900])
    a = PersonSpec((2800, 1500), wander_s=0, speed_mm_s=900.0, start_heading_deg=90.0,
                   route=(Waypoint(2800, 4500, float("inf")),))
    b = PersonSpec((3200, 4500), wander_s=0, speed_mm_s=900.0, start_heading_deg=-90.0,
                   route=(Waypoint(3200, 1500, float("inf")),))
    return simulate("paper", seed=seed, seconds=5.0, depth=False, sensors=[sensor],
                    people=[a, b], room=Room(), tracking=model)


def test_people_who_cross_can_leave_with_each_others_ids():
    def owners(sim):
        seen = {}
        for t in sim.truth:
            for i, src in enumerate(t.sources):
                if "sensor0" in src:
                    seen.setdefault(src["sensor0"], set()).add(i)
        return seen

    swapped = owners(_crossing(TrackingModel(swap_chance=1.0, swap_mm=800.0)))
    assert any(len(people) == 2 for people in swapped.values()), swapped
    plain = owners(_crossing(TrackingModel(swap_chance=0.0, swap_mm=800.0)))
    assert all(len(people) == 1 for people in plain.values()), plain


def test_ghosts_are_short_extra_bodies_nobody_is():
    model = TrackingModel(ghosts_per_min=60.0)
    sim = simulate("exercise", seed=0, seconds=8, depth=False, tracking=model)
    ghosts: dict[tuple, list[int]] = {}
    for sid in sim.sensor_ids:
        real_ids = set(tracks(sim, sid))
        for k, f in enumerate(sim.bodies(sid)):
            for n, body_id in enumerate(f.ids.tolist()):
                if body_id not in real_ids:
                    ghosts.setdefault((sid, body_id), []).append(k)
                    assert np.mean(f.confidence[n] == Confidence.LOW) > 0.4
    assert len(ghosts) >= 3
    for frames in ghosts.values():
        assert 2 <= len(frames) <= 8 and frames == list(range(frames[0], frames[-1] + 1))
    none = simulate("exercise", seed=0, seconds=8, depth=False, tracking=TrackingModel())
    assert all(f.n_bodies <= 1 for sid in none.sensor_ids for f in none.bodies(sid))


def test_a_tracker_restart_changes_every_id_of_a_sensor_at_once():
    model = TrackingModel(restarts_per_min=20.0)
    sim = simulate("stepback", seed=0, seconds=9, depth=False, tracking=model)
    restarts = 0
    for sid in sim.sensor_ids:
        frames = sim.bodies(sid)
        for prev, cur in zip(frames[:-1], frames[1:], strict=True):
            if prev.n_bodies == cur.n_bodies == 2 and not set(prev.ids) & set(cur.ids):
                restarts += 1
    assert restarts >= 2
    plain = simulate("stepback", seed=0, seconds=9, depth=False, tracking=TrackingModel())
    assert all(len({i for f in plain.bodies(s) for i in f.ids.tolist()}) == 2
               for s in plain.sensor_ids)


def _pair_scatter_deg(model):
    sim = simulate("exercise", seed=1, seconds=8, depth=False, tracking=model)
    a, b = sim.sensor_ids
    Ra, Rb = (sim.extrinsics.pose(s)[:3, :3] for s in (a, b))
    angles = []
    for fa, fb in zip(sim.bodies(a), sim.bodies(b), strict=True):
        if fa.n_bodies != 1 or fb.n_bodies != 1:
            continue
        ma = Ra @ quat_to_matrix(fa.quat_wxyz[0])
        mb = Rb @ quat_to_matrix(fb.quat_wxyz[0])
        rel = np.einsum("jik,jil->jkl", ma, mb)
        cos = np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)
        angles.append(np.degrees(np.arccos(cos)))
    return np.concatenate(angles)


def test_joint_orientations_scatter_between_sensors_as_real_ones_do():
    # Issue 9 on real pairs: per-joint rotations scatter 12 deg (median), 11.5 % over 30 deg
    # (mirrored joint frames among them).
    real = _pair_scatter_deg(TrackingModel.realistic())
    assert 9.0 <= np.median(real) <= 15.0
    assert 0.07 <= np.mean(real > 30) <= 0.17
    assert np.mean(real > 150) > 0.02  # frames turned about their bone
    basic = _pair_scatter_deg(TrackingModel())
    assert np.mean(basic > 150) < 0.002
