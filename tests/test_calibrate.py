"""calibrate: skeleton association and fitting, pose graph, world frame, manual poses, the API."""

from __future__ import annotations

import json

import numpy as np
import pytest
from support import relative_to_reference
from test_calibrate_synth import (
    BodyFrame,
    J,
    look_at,
    make_session,
    write_streams,
)

from kinfuse.calibrate import calibrate, graph
from kinfuse.calibrate.associate import associate
from kinfuse.calibrate.average import estimate_skeleton_average
from kinfuse.calibrate.bodies import SensorBodies, interpolate_track
from kinfuse.calibrate.estimate import PairEstimate
from kinfuse.calibrate.fit import centre_joints, fit_rigid, resolve_flips
from kinfuse.calibrate.manual import pose_from_angles, read_poses
from kinfuse.calibrate.skeleton import estimate_skeleton
from kinfuse.calibrate.sources import mkv_sensor
from kinfuse.calibrate.world import find_floor, ransac_plane, world_from_reference
from kinfuse.errors import CalibrationError, FormatError, UsageError
from kinfuse.geometry import apply_transform, invert_transform, make_transform, transform_error
from kinfuse.io.extrinsics import read_extrinsics
from kinfuse.skeleton import K4ABT32


def _bodies(name, t, pos, q, conf, ids=None) -> SensorBodies:
    ids = np.ones(len(t), int) if ids is None else ids
    frames = (BodyFrame(int(t[k]), k, np.array([ids[k]]), pos[k:k + 1], q[k:k + 1],
                        conf[k:k + 1]) for k in range(len(t)))
    return SensorBodies.from_frames(name, K4ABT32, frames)


def _truth(poses, src, dst="k0"):
    return invert_transform(poses[dst]) @ poses[src]


@pytest.fixture(scope="module")
def walk():
    return make_session(seconds=30, seed=3)


# --- association and the skeleton fit ------------------------------------------------------------


def test_interpolation_follows_a_linear_track_and_refuses_gaps():
    t = np.array([0, 33_000, 66_000, 300_000], dtype=np.int64)
    pos = np.zeros((4, J, 3))
    pos[:, :, 0] = t[:, None] / 1000.0  # x in mm = time in ms
    pos[:, :, 1] = np.arange(J) * 20.0  # joints spread out as a body's are (not one point)
    b = _bodies("a", t, pos, np.tile([1.0, 0, 0, 0], (4, J, 1)), np.full((4, J), 2, np.uint8))
    valid, p, _, _ = interpolate_track(b, b.track(1), np.array([16_500, 49_500, 200_000]))
    assert valid.tolist() == [True, True, False]  # 66 ms -> 300 ms is a gap
    np.testing.assert_allclose(p[:2, 0, 0], [16.5, 49.5])


def test_skeleton_recovers_the_relative_pose_despite_flips_and_noise(walk):
    session, poses = walk
    a, b = (_bodies(n, *session[n]) for n in ("k1", "k0"))
    corr = associate(a, b)
    est = estimate_skeleton(corr, K4ABT32)
    rot, trans = transform_error(est.T, _truth(poses, "k1"))
    assert rot < 0.3 and trans < 25  # the slow per-sensor bias (15 mm) limits translation
    assert est.info["flipped_frames"] > 100  # the person walks away from each sensor half the time
    assert 20 < est.residual_rms_mm < 60


def test_flip_repair_finds_the_frames_seen_mirrored():
    flips = {}
    session, poses = make_session(seconds=20, seed=3, flips=flips)
    a, b = (_bodies(n, *session[n]) for n in ("k1", "k0"))
    corr = associate(a, b)
    centre = centre_joints(K4ABT32)
    w = corr.joint_weights()
    T0, _ = fit_rigid(corr.src_mm[:, centre], corr.dst_mm[:, centre], w[:, centre])
    _, _, found = resolve_flips(T0, corr.src_mm, corr.dst_mm, w, K4ABT32.mirror)
    # only a flip in one of the two sensors shows; frames are at 30 Hz from t = 0
    truth = (flips["k1"] ^ flips["k0"])[np.round(corr.t_usec * 30e-6).astype(int)]
    assert truth.sum() > 100
    assert (found == truth).mean() > 0.97
    est = estimate_skeleton(corr, K4ABT32)
    assert est.info["flipped_frames"] == pytest.approx(truth.sum(), rel=0.05)


def test_skeleton_average_is_within_twice_the_skeleton_error(walk):
    session, poses = walk
    a, b = (_bodies(n, *session[n]) for n in ("k1", "k0"))
    corr = associate(a, b)
    avg = estimate_skeleton_average(corr, K4ABT32)
    skel = estimate_skeleton(corr, K4ABT32)
    assert avg.method == "skeleton-average"
    rot, trans = transform_error(avg.T, _truth(poses, "k1"))
    rot_s, trans_s = transform_error(skel.T, _truth(poses, "k1"))
    assert rot < max(2 * rot_s, 0.3) and trans < 2 * trans_s
    assert avg.points_used > 10000


def test_skeleton_average_rejects_mirrored_joint_frames_and_refuses_noise(walk):
    from scipy.spatial.transform import Rotation

    session, poses = walk
    a, b = (_bodies(n, *session[n]) for n in ("k1", "k0"))
    corr = associate(a, b)
    rng = np.random.default_rng(3)
    bad = rng.random(corr.dst_quat.shape[:2]) < 0.25  # a quarter of the joint frames turned
    turn = Rotation.from_rotvec(np.pi * np.array([0, 0, 1.0]))  # 180 deg: a mirrored frame
    q = corr.dst_quat.copy()
    xyzw = (turn * Rotation.from_quat(q[bad][:, [1, 2, 3, 0]])).as_quat()
    q[bad] = xyzw[:, [3, 0, 1, 2]]
    from dataclasses import replace

    avg = estimate_skeleton_average(replace(corr, dst_quat=q), K4ABT32)
    assert 0.6 < avg.info["rotations_kept"] < 0.8
    assert transform_error(avg.T, _truth(poses, "k1"))[0] < 0.5
    noise = Rotation.random(int(np.prod(q.shape[:2])), random_state=4).as_quat()[:, [3, 0, 1, 2]]
    with pytest.raises(CalibrationError, match="do not agree on one rotation"):
        estimate_skeleton_average(replace(corr, dst_quat=noise.reshape(q.shape)), K4ABT32)


def test_the_reference_person_is_found_among_other_bodies_and_new_ids(walk):
    session, poses = walk
    t, pos, q, conf = session["k1"]
    t0, pos0, q0, conf0 = session["k0"]
    F = len(t)
    # k1 loses the person half way and re-finds them under a new id; a second person (a static
    # bystander who shuffles) is in both views with unrelated ids for 70% of the time: the
    # walker, co-visible the whole time under two ids, is the reference person, never mixed
    # with the bystander.
    ids1 = np.where(np.arange(F) < F // 2, 7, 8)
    there = np.arange(F) < 0.7 * F
    rng = np.random.default_rng(5)
    other_w = np.tile(np.array([[1500.0, 1500.0, 0]]), (F, 1)) + rng.normal(0, 5, (F, 3))
    from test_calibrate_synth import TEMPLATE_MM
    other_world = TEMPLATE_MM[None] + other_w[:, None, :]

    def frames(tt, p, qq, cc, ids, T, other_id):
        W2S = invert_transform(T)
        o = apply_transform(W2S, other_world)
        for k in range(F):
            n = 2 if there[k] else 1
            yield BodyFrame(int(tt[k]), k, np.array([ids[k], other_id])[:n],
                            np.stack([p[k], o[k]])[:n], np.stack([qq[k], qq[k]])[:n],
                            np.stack([cc[k], cc[k]])[:n])

    a = SensorBodies.from_frames("k1", K4ABT32, frames(t, pos, q, conf, ids1, poses["k1"], 3))
    b = SensorBodies.from_frames("k0", K4ABT32, frames(t0, pos0, q0, conf0, np.ones(F, int),
                                                       poses["k0"], 9))
    corr = associate(a, b)
    used = {(s, d) for s, d, _ in corr.track_pairs}
    assert used == {(7, 1), (8, 1)}
    rot, trans = transform_error(estimate_skeleton(corr, K4ABT32).T, _truth(poses, "k1"))
    assert rot < 0.3 and trans < 25  # the slow per-sensor bias (15 mm) limits translation
    with pytest.raises(CalibrationError, match="no body with id 42"):
        associate(a, b, dst_body=42)


def test_bad_input_says_what_to_record(walk):
    session, _ = walk
    t, pos, q, conf = session["k1"]
    t0, pos0, q0, conf0 = session["k0"]
    b = _bodies("k0", t0, pos0, q0, conf0)
    late = _bodies("k1", t + 100_000_000, pos, q, conf)
    with pytest.raises(CalibrationError, match="no person is seen by both at the same time"):
        associate(late, b)
    short = _bodies("k1", t[:20], pos[:20], q[:20], conf[:20])
    with pytest.raises(CalibrationError, match=r"only \d+ frames.*record longer"):
        associate(short, b)
    # a person standing in place is not degenerate: 32 joints span a volume
    still, poses = make_session(seconds=10, still=True, seed=4)
    est = estimate_skeleton(associate(_bodies("k1", *still["k1"]), _bodies("k0", *still["k0"])),
                            K4ABT32)
    rot, _ = transform_error(est.T, _truth(poses, "k1"))
    assert rot < 0.5 and max(est.info["sigma_rot_deg_xyz"]) < 0.5
    assert min(est.info["joint_spread_mm"]) > 30


# --- pose graph ----------------------------------------------------------------------------------


def _edge(poses, src, dst, rot_deg=0.0, trans_mm=0.0, sigma=(0.1, 5.0)):
    T = _truth(poses, src, dst)
    if rot_deg or trans_mm:
        from scipy.spatial.transform import Rotation
        T = T @ make_transform(Rotation.from_euler("z", rot_deg, degrees=True).as_matrix(),
                               (trans_mm, 0, 0))
    return PairEstimate(src, dst, T, "skeleton", rot_sigma_deg=sigma[0], trans_sigma_mm=sigma[1])


def test_pose_graph_spreads_a_loop_error_by_the_edge_uncertainties():
    poses = {f"k{i}": look_at((3000 * np.cos(a), 3000 * np.sin(a), 1500), (0, 0, 900))
             for i, a in enumerate(np.radians([0, 90, 180, 270]))}
    edges = [_edge(poses, "k1", "k0"), _edge(poses, "k2", "k1"), _edge(poses, "k3", "k2"),
             _edge(poses, "k3", "k0", rot_deg=1.0, trans_mm=40, sigma=(1.0, 50.0)),
             _edge(poses, "k2", "k0", sigma=(0.1, 5.0))]
    sol = graph.solve(list(poses), "k0", edges)
    for s in ("k1", "k2", "k3"):
        rot, trans = transform_error(sol.sensor_to_ref[s], _truth(poses, s))
        assert rot < 0.1 and trans < 5, s  # the uncertain edge hardly moves the others
    bad = [e for e in sol.loop_closure if {e["src"], e["dst"]} == {"k3", "k0"}]
    assert bad and bad[0]["rot_deg"] == pytest.approx(1.0, abs=0.05)


def test_a_sensor_without_overlap_is_named():
    poses = {f"k{i}": look_at((3000, 1000 * i, 1500), (0, 0, 900)) for i in range(3)}
    with pytest.raises(CalibrationError, match="sensor k2 overlaps none of the others"):
        graph.solve(list(poses), "k0", [_edge(poses, "k1", "k0")], {"k2": "no person seen"})


# --- world frame ---------------------------------------------------------------------------------


def test_floor_ransac_ignores_wall_and_table_and_sets_z_up():
    rng = np.random.default_rng(2)
    T = look_at((0, 0, 1600), (3000, 500, 0))  # sensor looking down at the floor
    floor = np.c_[rng.uniform(500, 5000, 30000), rng.uniform(-2000, 2000, 30000), np.zeros(30000)]
    wall = np.c_[np.full(40000, 5000.0), rng.uniform(-2000, 2000, 40000), rng.uniform(0, 2500, 40000)]
    table = np.c_[rng.uniform(2000, 2800, 8000), rng.uniform(-400, 400, 8000), np.full(8000, 750.0)]
    world = np.vstack([floor, wall, table]) + rng.normal(0, 3, (78000, 3))
    pts = apply_transform(invert_transform(T), world)
    spine = invert_transform(T)[:3, :3] @ np.array([0, 0, 1.0])
    f = find_floor(pts, None, spine + rng.normal(0, 0.05, 3), None)
    assert f.source == "depth"
    W = world_from_reference(f)
    rot, trans = transform_error(invert_transform(W @ invert_transform(T)), np.eye(4))
    # world <- reference equals the truth up to a yaw and a shift in the floor plane
    up = W[:3, :3] @ invert_transform(T)[:3, :3] @ np.array([0, 0, 1.0])
    assert np.degrees(np.arccos(up[2])) < 0.3
    assert f.d_mm == pytest.approx(1600, abs=5)
    origin = apply_transform(W, np.zeros(3))
    assert origin[2] == pytest.approx(1600, abs=5) and abs(origin[0]) < 1 and abs(origin[1]) < 1
    view = W[:3, :3] @ np.array([0, 0, 1.0])
    assert view[1] == pytest.approx(0, abs=1e-9) and view[0] > 0  # x along the view on the floor


def test_floor_without_depth_uses_gravity_and_feet():
    up = np.array([0.0, -0.9, -0.1])
    up /= np.linalg.norm(up)
    rng = np.random.default_rng(1)
    feet = rng.normal(0, 300, (500, 3))
    feet -= np.outer(feet @ up, up)  # on the plane through the sensor ...
    feet += up * (-1500 + 40)  # ... moved 1.5 m down, feet 40 mm above the floor
    f = find_floor(None, up, None, feet)
    assert f.source == "imu+feet"
    assert f.d_mm == pytest.approx(1500, abs=30)
    assert ransac_plane(np.zeros((10, 3)), up) is None


# --- manual --------------------------------------------------------------------------------------


def test_manual_angles_follow_the_documented_convention(tmp_path):
    T = pose_from_angles((1000, 0, 1500), yaw_deg=90, pitch_deg=-20)
    assert T[:3, 2] @ np.array([0, 1, 0]) > 0.9 and T[2, 2] < 0  # looks toward +y and down
    np.testing.assert_allclose(T[:3, 3], [1000, 0, 1500])
    p = tmp_path / "poses.yaml"
    p.write_text("sensors:\n  a: {position_mm: [0, 0, 1500], yaw_deg: 0}\n"
                 f"  b: {{sensor_to_world: {T.tolist()}}}\n")
    r = calibrate([p], method="manual", output=tmp_path / "ext.json")
    ext = read_extrinsics(tmp_path / "ext.json")
    np.testing.assert_allclose(ext.pose("b"), T, atol=1e-6)
    assert r.reference == "a" and ext.diagnostics["a"]["method"] == "manual"


def test_manual_errors_name_the_key(tmp_path):
    p = tmp_path / "poses.json"
    p.write_text(json.dumps({"sensors": {"a": {"position_mm": [0, "x", 0]}}}))
    with pytest.raises(FormatError, match=r"sensors\.a\.position_mm\[1\]"):
        read_poses(p)
    p.write_text(json.dumps({"sensors": {"a": {"sensor_to_world": np.eye(4).tolist(),
                                               "yaww_deg": 3}}}))
    with pytest.raises(FormatError, match="yaww_deg.*unknown key"):
        read_poses(p)
    p.write_text(json.dumps({"sensors": {"a": {"sensor_to_world": (2 * np.eye(4)).tolist()}}}))
    with pytest.raises(FormatError, match="rigid"):
        read_poses(p)


# --- inputs and the API --------------------------------------------------------------------------


def test_mkv_sensor_id_rules(tmp_path):
    (tmp_path / "session.json").write_text(json.dumps(
        {"sensors": {"left": {"serial": "000123"}, "right": {"serial": "000456"}}}))
    assert mkv_sensor(str(tmp_path / "x.mkv"), "000456", set()) == "right"
    other = tmp_path / "o"
    other.mkdir()
    assert mkv_sensor(str(other / "k0.mkv"), "999", {"999", "k0"}) == "999"  # serial = stream id
    assert mkv_sensor(str(other / "k0.mkv"), "999", {"k0"}) == "k0"  # <sensor>.mkv beside streams
    assert mkv_sensor(str(other / "cam.mkv"), "999", {"k0"}) == "999"


def test_calibrate_four_sensors_from_files(tmp_path):
    session, poses = make_session(seconds=30, n_sensors=4, seed=6)
    paths = write_streams(tmp_path, session)
    out = tmp_path / "extrinsics.json"
    r = calibrate(paths, output=out, world="sensor")
    assert r.method == "skeleton" and r.reference == "k0"
    ext = read_extrinsics(out)
    for s in ("k1", "k2", "k3"):
        rot, trans = transform_error(ext.pose(s), _truth(poses, s))
        assert rot < 0.3 and trans < 40, s  # translation is limited by the per-sensor bias
        d = ext.diagnostics[s]
        assert d["method"] == "skeleton" and d["frames_used"] > 500 and d["residual_rms_mm"] > 0
    assert len(r.loop_closure) == 3  # 6 pairs, 3 in the tree
    np.testing.assert_allclose(ext.pose("k0"), np.eye(4), atol=1e-9)


def test_floor_world_from_skeletons_only_warns(tmp_path):
    session, poses = make_session(seconds=20, seed=7)
    r = calibrate(write_streams(tmp_path, session))
    assert r.extrinsics.world["frame"] == "floor" and r.floor["source"] == "spine+feet"
    assert any("spines and feet" in w for w in r.warnings)
    W = r.extrinsics.pose("k0")
    assert W[2, 3] == pytest.approx(poses["k0"][2, 3], abs=80)  # sensor height above the floor
    up_truth = poses["k0"][:3, :3].T @ np.array([0, 0, 1.0])  # true up in the sensor frame
    assert np.degrees(np.arccos(W[2, :3] @ up_truth)) < 3
    rot, _ = transform_error(relative_to_reference(r, "k1"), _truth(poses, "k1"))
    assert rot < 0.3


def test_failed_calibration_writes_nothing(tmp_path):
    session, _ = make_session(seconds=10, seed=8)
    t, pos, q, conf = session["k1"]
    out = tmp_path / "extrinsics.json"
    with pytest.raises(CalibrationError, match=r"look (0.99|1.00|1.01) s apart"):
        calibrate(write_streams(tmp_path, dict(session, k1=(t + 1_000_000, pos, q, conf))),
                  output=out)
    assert not out.exists() and not list(tmp_path.glob("extrinsics*"))
    with pytest.raises(CalibrationError, match="only one sensor"):
        calibrate(write_streams(tmp_path, {"k0": session["k0"]}), output=out)
    with pytest.raises(UsageError, match="sensor k0: no MKV"):
        calibrate(write_streams(tmp_path, session), method="icp", output=out)
    with pytest.raises(UsageError, match="unknown method"):
        calibrate(write_streams(tmp_path, session), method="magic")
    assert not out.exists()


def test_three_sensors_one_without_overlap_is_named(tmp_path):
    session, _ = make_session(seconds=20, n_sensors=3, seed=9)
    t, pos, q, conf = session["k2"]
    session["k2"] = (t + 10**9, pos, q, conf)  # k2's recording is from another time
    with pytest.raises(CalibrationError, match="sensor k2 overlaps none of the others"):
        calibrate(write_streams(tmp_path, session), world="sensor")
