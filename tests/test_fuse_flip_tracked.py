"""Left/right labelling in the tracked matcher: the face, the sensors' sides and the track's
history decide; walking direction does not (people step back)."""

from __future__ import annotations

import numpy as np
from synthetic import rest_pose

from kinfuse.fuse.flip import FlipDetector
from kinfuse.fuse.match_tracked import TrackedMatcher
from kinfuse.fuse.merge import Merger
from kinfuse.fuse.pipeline import fuse_instant
from kinfuse.fuse.sides import facing_sensor_cos
from kinfuse.fuse.world import Observations
from kinfuse.skeleton import K4ABT32

J = K4ABT32.n_joints
FRAME = 33_333
HIP_LEFT = K4ABT32.index("HIP_LEFT")
UP = np.array([0.0, 0.0, 1.0])
FACE = [K4ABT32.index(n) for n in ("NOSE", "EYE_LEFT", "EYE_RIGHT")]


def _body(xy, rng, mirrored=False, face_too=True) -> np.ndarray:
    """The rest skeleton (facing +y) at xy, jittered. mirrored: as a tracker that took the back
    for the front reports it: left and right labels swapped and, with face_too, the face put
    on the back of the head (so face and torso agree: the face cannot tell)."""
    pose = rest_pose() + [xy[0], xy[1], 0.0] + rng.normal(0.0, 5.0, (J, 3))
    if not mirrored:
        return pose
    m = pose[K4ABT32.mirror]
    if face_too:
        head = m[K4ABT32.index("HEAD")]
        m[FACE, :2] = 2 * head[:2] - m[FACE, :2]
    return m


def _run(m: TrackedMatcher, frames, face_conf=None):
    """frames: per frame [(sensor, body_id, (J, 3))]; returns per frame the fused skeletons
    {id: (J, 3)} of the output people, after flip repair and merging. face_conf: {sensor:
    confidence of its face joints} (others MEDIUM)."""
    flipper, merger = FlipDetector(K4ABT32), Merger()
    out = []
    for k, bodies in enumerate(frames):
        t = k * FRAME
        n = len(bodies)
        conf = np.full((n, J), 2, np.uint8)
        for i, b in enumerate(bodies):
            conf[i, FACE] = (face_conf or {}).get(b[0], 2)
        obs = Observations(np.array([b[0] for b in bodies], np.int64),
                           np.array([b[1] for b in bodies], np.int64),
                           np.stack([b[2] for b in bodies]) if n else np.zeros((0, J, 3)),
                           np.tile([1.0, 0, 0, 0], (n, J, 1)), conf, np.zeros(n, bool))
        groups, pos, _, _ = fuse_instant(t, obs, m, flipper, merger)
        out.append({g.id: pos[i] for i, g in enumerate(groups) if g.output})
    return out


def _left_hip_x(frame_out) -> float:
    (pos,) = frame_out.values()
    return float(pos[HIP_LEFT, 0] - pos[K4ABT32.pelvis_index, 0])


def seen_from_behind(pos_mm, sensor_mm, up, joint_set):
    """Bodies whose labelling faces away from their sensor (mirror_model's test)."""
    return facing_sensor_cos(pos_mm, sensor_mm, up, joint_set) < -0.5


def test_seen_from_behind_is_about_the_labelling_and_the_sensor():
    rng = np.random.default_rng(1)
    body = _body((0, 2000), rng)[None]  # facing +y
    behind, front = np.array([[0.0, 0.0, 1500]]), np.array([[0.0, 4000.0, 1500]])
    assert seen_from_behind(body, behind, UP, K4ABT32).tolist() == [True]
    assert seen_from_behind(body, front, UP, K4ABT32).tolist() == [False]
    # A mirror image of someone seen from behind faces the sensor: not trusted.
    mirrored = body[:, K4ABT32.mirror]
    assert seen_from_behind(mirrored, behind, UP, K4ABT32).tolist() == [False]
    side = np.array([[3000.0, 2000.0, 1500]])
    assert seen_from_behind(body, side, UP, K4ABT32).tolist() == [False]
    # The same in a world whose up is -y (a camera frame): rotate everything.
    R = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # z up -> -y up
    assert seen_from_behind(body @ R.T, behind @ R.T, R @ UP, K4ABT32).tolist() == [True]
    assert seen_from_behind(body @ R.T, front @ R.T, R @ UP, K4ABT32).tolist() == [False]


def test_a_body_whose_face_shows_the_swap_is_relabelled_at_once():
    """A tracker swapping only the labels leaves the face in front: the torso labelled facing
    backwards and the face disagree, so the body is relabelled from the first frame, with no
    sensor pose and no history."""
    rng = np.random.default_rng(5)
    frames = [[(0, 1, _body((0, 2000), rng, mirrored=k < 20, face_too=False))] for k in range(40)]
    out = _run(TrackedMatcher(K4ABT32, 1, up=UP), frames)
    assert all(_left_hip_x(f) < 0 for f in out if f)
    # Without an up from the extrinsics, it comes from the people (their spines point up).
    out = _run(TrackedMatcher(K4ABT32, 1), frames)
    assert all(_left_hip_x(f) < 0 for f in out if f)


def test_a_track_started_mirrored_follows_a_body_seen_from_behind():
    """Sensor 0 stands behind a person who stands still; their first 20 frames come mirrored
    (face and all: the track takes that labelling), then correct. With the sensor's pose the
    track is turned at once (a body facing away from its sensor cannot be a mirror image)."""
    rng = np.random.default_rng(2)
    frames = [[(0, 1, _body((0, 2000), rng, mirrored=k < 20))] for k in range(60)]
    sensor = np.eye(4)
    sensor[:3, 3] = [0.0, 0.0, 2500.0]  # behind them (they face +y)
    blind = _run(TrackedMatcher(K4ABT32, 1), frames)
    aware = _run(TrackedMatcher(K4ABT32, 1, sensor_to_world=[sensor]), frames)
    # Truth: the left hip is at -x. Mirrored output has it at +x.
    assert _left_hip_x(blind[10]) > 0 and _left_hip_x(aware[10]) > 0  # nobody can know yet
    assert all(_left_hip_x(f) < 0 for f in aware[21:])
    # Without the pose nothing can tell: the correct body relabelled to fit the track has its
    # face against its torso, exactly as a rightly repaired mirror image (whose tracker put the
    # face on its camera's side) has, so that face is no evidence and the history stands.
    assert all(_left_hip_x(f) > 0 for f in blind[21:])


def test_people_stepping_back_are_not_turned_around():
    """Someone walking backwards (they face +y and move along -y at 500 mm/s, as people
    stepping back between exercises do), reported right by the sensor: their labelling stays,
    whether the face is seen or not (issue 10: a facing-versus-walking rule turned them)."""
    rng = np.random.default_rng(3)
    frames = [[(0, 1, _body((0, 3500 - 16.7 * k), rng))] for k in range(90)]
    assert all(_left_hip_x(f) < 0 for f in _run(TrackedMatcher(K4ABT32, 1, up=UP), frames)[3:])
    faceless = []  # the nose where the ears are: no face direction
    ears = [K4ABT32.index("EAR_LEFT"), K4ABT32.index("EAR_RIGHT")]
    for fr in frames:
        body = fr[0][2].copy()
        body[K4ABT32.index("NOSE")] = body[ears].mean(0)
        faceless.append([(0, 1, body)])
    m = TrackedMatcher(K4ABT32, 1, up=UP)
    out = _run(m, faceless)
    assert all(_left_hip_x(f) < 0 for f in out[3:]) and m.turned_by_face == 0


def test_a_track_labelled_mirrored_is_turned_when_its_face_disagrees():
    """The track's labelling came mirrored (face and all, so nothing could tell); later the
    same body comes with its face in front but still label-swapped: the face evidence turns
    the track once it has done so face_frames frames in a row, and it stays turned once the
    tracker reports the body right."""
    rng = np.random.default_rng(6)
    frames = ([[(0, 1, _body((0, 2000), rng, mirrored=True))] for _ in range(20)]
              + [[(0, 1, _body((0, 2000), rng, mirrored=True, face_too=False))] for _ in range(10)]
              + [[(0, 1, _body((0, 2000), rng))] for _ in range(20)])
    m = TrackedMatcher(K4ABT32, 1, up=UP)
    out = _run(m, frames)
    assert _left_hip_x(out[10]) > 0  # nothing could tell yet
    assert all(_left_hip_x(f) < 0 for f in out[19 + m.face_frames:])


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


def _front_and_back():
    """Sensor 0 in front of a person at (0, 2000) who faces +y, sensor 1 behind them."""
    front, back = np.eye(4), np.eye(4)
    front[:3, 3] = [0.0, 4500.0, 1500.0]
    back[:3, 3] = [0.0, -500.0, 1500.0]
    return [front, back]


def test_a_person_seen_from_behind_and_from_the_front_keeps_the_front_sensors_labels():
    """The front sensor sees them first (its face joints LOW: far away), then the sensor behind
    joins with a realistic mirror image (labels swapped, face on its side of the head, MEDIUM).
    The history relabels the mirror image; its face, now pointing backwards, must not turn the
    track around (it drags the fused face to the back of the head)."""
    rng = np.random.default_rng(7)
    frames = [[(0, 1, _body((0, 2000), rng))] for _ in range(15)]
    frames += [[(0, 1, _body((0, 2000), rng)), (1, 1, _body((0, 2000), rng, mirrored=True))]
               for _ in range(60)]
    for poses in (None, _front_and_back()):
        m = TrackedMatcher(K4ABT32, 2, up=UP, sensor_to_world=poses)
        out = _run(m, frames, face_conf={0: 1})
        assert sum(bool(f) for f in out) > 60
        assert all(_left_hip_x(f) < 0 for f in out if f), poses is None
        assert m.turned_by_face == 0


def test_a_track_mirrored_at_the_start_is_revised_when_a_front_side_sensor_sees_it():
    """Only the sensor behind sees them at first, mirrored (face and all): nothing can tell,
    the track starts mirrored. Then they turn a little and the sensor behind reports them right
    (facing away from it) while the front sensor reports them right too: two sensors on
    different sides agreeing, one of them seeing the back as a back, revise the track."""
    rng = np.random.default_rng(8)
    frames = [[(1, 1, _body((0, 2000), rng, mirrored=True))] for _ in range(20)]
    frames += [[(0, 1, _body((0, 2000), rng)), (1, 1, _body((0, 2000), rng))]
               for _ in range(40)]
    m = TrackedMatcher(K4ABT32, 2, up=UP, sensor_to_world=_front_and_back())
    out = _run(m, frames, face_conf={0: 1})
    assert _left_hip_x(out[10]) > 0  # nobody can know yet
    assert all(_left_hip_x(f) < 0 for f in out[25:] if f)


def _turned(xy, heading_rad, rng, mirrored=False) -> np.ndarray:
    """_body turned about the vertical through its pelvis: it faces (-sin, cos) of heading."""
    pose = _body((0, 0), rng, mirrored=mirrored)
    c, s = np.cos(heading_rad), np.sin(heading_rad)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    pelvis = pose[K4ABT32.pelvis_index] * [1, 1, 0]
    return (pose - pelvis) @ R.T + pelvis + [xy[0], xy[1], 0.0]


def _left_of_facing(frame_out, heading_rad) -> float:
    """How far the fused left hip is on the person's left (mm; negative: mirrored)."""
    (pos,) = frame_out.values()
    left = np.array([-np.cos(heading_rad), -np.sin(heading_rad), 0.0])  # facing x up
    return float((pos[HIP_LEFT] - pos[K4ABT32.pelvis_index]) @ left)


def test_a_mirrored_track_that_turns_with_the_person_is_still_repaired():
    """Sensor 1 sees a person from behind and reports them mirrored (facing it); sensor 0, in
    front, reports them right. Sensor 0 loses them; they turn round to face sensor 1, whose
    track stays mirrored (real k4abt: for the whole life of the track), so its body now faces
    away from sensor 1 as labelled. That is no proof of a right labelling (a mirrored track
    turns with the person): the history's repair stands."""
    rng = np.random.default_rng(9)
    poses = [np.eye(4), np.eye(4)]
    poses[0][:3, 3] = [0.0, 0.0, 1500.0]
    poses[1][:3, 3] = [0.0, 4500.0, 1500.0]
    xy, away = (0.0, 2200.0), np.pi  # facing -y: towards sensor 0, their back to sensor 1
    frames, headings = [], []
    for k in range(90):
        h = away if k < 30 else max(0.0, away - np.radians(6.0) * (k - 30))  # turn to face +y
        bodies = [(1, 5, _turned(xy, h, rng, mirrored=True))]
        if k < 25:
            bodies.insert(0, (0, 3, _turned(xy, h, rng)))
        frames.append(bodies)
        headings.append(h)
    for k in range(90):
        assert (k < 25) == (len(frames[k]) == 2)
    m = TrackedMatcher(K4ABT32, 2, up=UP, sensor_to_world=poses)
    out = _run(m, frames, face_conf={1: 1})  # sensor 1 a little less sure: the vote picks it
    side = [_left_of_facing(f, h) for f, h in zip(out, headings, strict=True) if f]
    assert len(side) > 80 and all(x > 0 for x in side)


def _face_behind(pose: np.ndarray) -> np.ndarray:
    """pose with its face joints put on the back of the head (labels as they were): what the
    small, often occluded face joints of a body seen at an angle look like for a frame or two."""
    out = pose.copy()
    head = out[K4ABT32.index("HEAD")]
    out[FACE, :2] = 2 * head[:2] - out[FACE, :2]
    return out


def test_a_face_behind_the_head_for_a_frame_or_two_does_not_turn_a_known_person():
    """A person tracked by one sensor, labelled right; for two frames their face joints point
    backwards (noise: labels unchanged). Relabelling their only body would turn their track for
    good (the repair then follows the track, and the relabelled body's face agrees with it), so
    a known person's body needs its face against its torso several frames in a row."""
    rng = np.random.default_rng(11)
    frames = []
    for k in range(60):
        body = _body((0, 2000), rng)
        frames.append([(0, 1, _face_behind(body) if k in (30, 31) else body)])
    m = TrackedMatcher(K4ABT32, 1, up=UP)
    out = _run(m, frames)
    assert sum(bool(f) for f in out) > 50
    assert all(_left_hip_x(f) < 0 for f in out if f)


def test_a_tracker_swapping_only_the_labels_mid_track_is_repaired_after_a_few_frames():
    """The same person; from frame 30 on the tracker swaps their labels but leaves the face in
    front (sides.py: then face and labelled torso disagree). After face_frames frames in a row
    the body is relabelled, and stays so."""
    rng = np.random.default_rng(12)
    frames = [[(0, 1, _body((0, 2000), rng, mirrored=k >= 30, face_too=False))]
              for k in range(70)]
    m = TrackedMatcher(K4ABT32, 1, up=UP)
    out = _run(m, frames)
    assert all(_left_hip_x(f) < 0 for f in out[30 + m.face_frames:] if f)
    assert all(_left_hip_x(f) < 0 for f in out[:30] if f)


def test_a_mirrored_body_handed_to_another_person_by_an_id_swap_stays_relabelled():
    """Sensor 0 reports B mirrored (B seen from behind; sensor 1 sees B as they are, so the
    repair relabels sensor 0's body). Then sensor 0's tracker follows the wrong person: its body
    id 2, mirror image and all, now shows A, who just came into view (no track to compare
    with), and B gets a new id. A body tracker's left/right fit belongs to its body track, so
    body 2 is still mirrored: A's new track must start relabelled (issue 20's crowd: tracked
    kept such a person mirrored for 5.5 s where the paper matcher, following the body, did
    not)."""
    rng = np.random.default_rng(7)
    a_xy, b_xy = (0.0, 2000.0), (1500.0, 2000.0)
    frames = [[(1, 5, _body(b_xy, rng))] for _ in range(15)]
    frames += [[(0, 2, _body(b_xy, rng, mirrored=True)), (1, 5, _body(b_xy, rng))]
               for _ in range(20)]
    frames += [[(0, 2, _body(a_xy, rng, mirrored=True)), (0, 9, _body(b_xy, rng)),
                (1, 5, _body(b_xy, rng))] for _ in range(20)]
    out = _run(TrackedMatcher(K4ABT32, 2), frames)
    truth = rest_pose()
    right_way = np.sign(truth[HIP_LEFT, 0] - truth[K4ABT32.pelvis_index, 0])
    assert right_way != 0
    for frame in out[-10:]:
        assert len(frame) == 2
        for pos in frame.values():
            side = np.sign(pos[HIP_LEFT, 0] - pos[K4ABT32.pelvis_index, 0])
            assert side == right_way
