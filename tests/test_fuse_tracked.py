"""The tracked matcher's bookkeeping: ids that survive new body ids, hiding and duplicates."""

from __future__ import annotations

import numpy as np
from synthetic import rest_pose

from kinfuse.fuse.flip import FlipDetector
from kinfuse.fuse.match_tracked import TrackedMatcher
from kinfuse.fuse.merge import Merger
from kinfuse.fuse.pipeline import fuse_instant
from kinfuse.fuse.world import Observations
from kinfuse.skeleton import K4ABT32

J = K4ABT32.n_joints
FRAME = 33_333


def _obs(bodies):
    """bodies: [(sensor, body_id, (x, y))] -> Observations sorted by sensor."""
    bodies = sorted(bodies)
    n = len(bodies)
    pos = np.stack([rest_pose() + [x, y, 0] for _, _, (x, y) in bodies]) if n else np.zeros((0, J, 3))
    return Observations(np.array([b[0] for b in bodies], np.int64),
                        np.array([b[1] for b in bodies], np.int64), pos,
                        np.tile([1.0, 0, 0, 0], (n, J, 1)), np.full((n, J), 2, np.uint8),
                        np.zeros(n, bool))


def _run(m: TrackedMatcher, frames):
    """Feed frames (lists of bodies) through matching, flip repair and merging; return per
    frame the output {(sensor, body_id): id}."""
    flipper, merger = FlipDetector(K4ABT32), Merger()
    out = []
    for k, bodies in enumerate(frames):
        t = k * FRAME
        obs = _obs(bodies)
        groups, _, _, _ = fuse_instant(t, obs, m, flipper, merger)
        out.append({(int(obs.sensor[n]), int(obs.body_id[n])): g.id
                    for g in groups if g.output for n in g.members})
    return out


def test_confirmation_delay_and_include():
    frames = [[(0, 1, (0, 2000))]] * 6
    confirm = _run(TrackedMatcher(K4ABT32, 2), frames)
    assert [bool(f) for f in confirm] == [False, False, True, True, True, True]
    include = _run(TrackedMatcher(K4ABT32, 2, isolated="include"), frames)
    assert all(include)
    # Seen by two sensors at once, a person needs fewer frames of evidence.
    both = _run(TrackedMatcher(K4ABT32, 2), [[(0, 1, (0, 2000)), (1, 4, (20, 2000))]] * 3)
    assert [len(f) for f in both] == [0, 2, 2] and len(set(both[1].values())) == 1


def test_new_body_id_of_a_sensor_joins_the_person():
    walk = [(10.0 * k, 2000.0) for k in range(40)]
    frames = [[(0, 1, p), (1, 5 if k < 20 else 9, (p[0] + 30, p[1]))] for k, p in enumerate(walk)]
    out = _run(TrackedMatcher(K4ABT32, 2), frames)
    ids = {i for f in out[3:] for i in f.values()}
    assert ids == {1}
    assert out[20][(1, 9)] == 1  # at once, no new tentative person


def test_hidden_person_keeps_their_id():
    frames = [[(0, 1, (0, 2000))]] * 10 + [[]] * 45 + [[(1, 3, (250, 2100))]] * 5
    out = _run(TrackedMatcher(K4ABT32, 2), frames)
    assert out[9] == {(0, 1): 1}
    assert out[55] == {(1, 3): 1}  # 1.5 s hidden, 27 cm away, another sensor: still person 1
    far = [[(0, 1, (0, 2000))]] * 10 + [[]] * 45 + [[(1, 3, (2500, 2000))]] * 5
    out = _run(TrackedMatcher(K4ABT32, 2), far)
    assert out[-1] == {(1, 3): 2}  # too far to have walked: someone new


def test_two_people_side_by_side_stay_apart():
    frames = [[(0, 1, (0, 2000)), (0, 2, (450, 2000)), (1, 7, (15, 2000)), (1, 8, (440, 2000))]
              for _ in range(30)]
    out = _run(TrackedMatcher(K4ABT32, 2), frames)
    last = out[-1]
    assert last[(0, 1)] == last[(1, 7)] != last[(0, 2)] == last[(1, 8)]


def test_duplicate_tracks_of_one_person_merge():
    """s1 first reports the person 40 cm off (a new track), then converges onto them."""
    frames = [[(0, 1, (0, 2000))]] * 5
    frames += [[(0, 1, (0, 2000)), (1, 4, (400 - 60 * min(k, 6), 2000))] for k in range(15)]
    out = _run(TrackedMatcher(K4ABT32, 2), frames)
    assert len(set(out[6].values())) == 1 or (1, 4) not in out[6]  # never shown as a second person
    assert out[-1] == {(0, 1): 1, (1, 4): 1}


def test_association_holds_then_lets_go():
    """A body that jumps far from its track is held out for a few frames, then let go."""
    frames = [[(0, 1, (0, 2000)), (1, 4, (0, 2000))]] * 10
    frames += [[(0, 1, (0, 2000)), (1, 4, (1200, 2000))]] * 8
    m = TrackedMatcher(K4ABT32, 2, drop_after=3)
    out = _run(m, frames)
    assert (1, 4) not in out[10] and (1, 4) not in out[11] and m.held >= 2
    assert out[-1][(1, 4)] != out[-1][(0, 1)]  # it became a person of its own


def _reference_step(frames) -> float:
    """How far (mm, along x) the merge reference of the one person in frames (lists of
    bodies, one per frame) is moved from where they were last seen, at the next frame."""
    m = TrackedMatcher(K4ABT32, 1)
    _run(m, frames)
    t = len(frames) * FRAME
    groups = m.step(t, _obs(frames[-1]))
    ref, has = m.references(t, groups)
    assert has.tolist() == [True]
    seen = m.pos[groups[0].person.row]
    return float(ref[0, K4ABT32.pelvis_index, 0] - seen[K4ABT32.pelvis_index, 0])


def test_the_merge_reference_moves_with_walkers_only():
    """A walker's reference for the merge is where they are now (one step of their velocity);
    someone swaying in place (the pelvis reversing) is compared with where they were seen."""
    walk = [[(0, 1, (40.0 * k, 2000.0))] for k in range(45)]  # 1.2 m/s along x for 1.5 s
    assert 30.0 < _reference_step(walk) < 50.0  # about one frame at 1.2 m/s
    sway = [[(0, 1, (12.0 * (k % 4 < 2), 2000.0))] for k in range(30)]  # back and forth
    assert _reference_step(sway) == 0.0


def test_a_step_back_above_walking_speed_is_not_predicted():
    """Stepping back or lunging, the pelvis passes 0.5 m/s and reverses within a second
    (issue 10): not a walk, so the reference is where they were seen. The same speed kept up
    for more than a stride, whichever way they face or go, is a walk."""
    back = [[(0, 1, (-25.0 * k, 2000.0))] for k in range(20)]  # 0.75 m/s for 0.67 s
    assert _reference_step(back) == 0.0
    turn = back + [[(0, 1, (-25.0 * 19 + 25.0 * k, 2000.0))] for k in range(1, 15)]
    assert _reference_step(turn) == 0.0  # forwards again: a new movement, not yet a walk
    kept = [[(0, 1, (-25.0 * k, 2000.0))] for k in range(70)]  # the same for 2.3 s, 1.75 m
    assert -30.0 < _reference_step(kept) < -15.0


def test_a_walk_goes_on_while_it_keeps_its_speed_and_direction():
    from kinfuse.fuse.match_tracked import walk_starts

    start = np.array([[100.0, 0, 0]] * 3 + [[np.nan] * 3])
    v_old = np.array([[1e-3, 0, 0]] * 4)
    v_new = np.array([[1e-3, 1e-4, 0], [-1e-3, 0, 0], [1e-4, 0, 0], [1e-3, 0, 0]])
    here = np.array([[900.0, 0, 0]] * 4)
    got = walk_starts(start, v_old, v_new, here, 5e-4)[:, 0]
    # on its way; turned back (a new movement from here); slowed down; just began
    assert got[0] == 100.0 and got[1] == 900.0 and np.isnan(got[2]) and got[3] == 900.0
