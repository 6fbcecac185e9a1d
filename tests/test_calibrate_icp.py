"""calibrate: the paper's ICP and the plane refinement on ray-cast depth, their self-checks and
bad inputs, MKV inputs end to end, checkerboard."""

from __future__ import annotations

import numpy as np
import pytest
from support import relative_to_reference
from test_calibrate_synth import (
    depth_intrinsics,
    look_at,
    make_session,
    render_depth,
    sensor_inputs,
    write_streams,
)

from kinfuse.calibrate import calibrate
from kinfuse.calibrate.api import AUTO_DEPTH_METHOD
from kinfuse.calibrate.clouds import static_depth, trim_depth_edges
from kinfuse.calibrate.planes import align_floors, refine_planes
from kinfuse.errors import CalibrationError, FormatError, UsageError
from kinfuse.geometry import invert_transform, make_transform, transform_error


@pytest.fixture(scope="module")
def scene():
    session, poses = make_session(seconds=10, seed=11, bias_mm=25)
    return session, poses, sensor_inputs(session, poses)


def _truth(poses, s="k1", ref="k0"):
    return invert_transform(poses[ref]) @ poses[s]


@pytest.fixture(scope="module")
def skeleton_error(scene):
    _, poses, inputs = scene
    skel = calibrate(inputs, method="skeleton", world="sensor")
    return transform_error(relative_to_reference(skel, "k1"), _truth(poses))


def test_icp_refines_the_skeleton_pose(scene, skeleton_error):
    """The paper's ICP on clouds cropped around the person, from the skeleton start."""
    _, poses, inputs = scene
    icp = calibrate(inputs, method="icp", world="sensor")
    e_icp = transform_error(relative_to_reference(icp, "k1"), _truth(poses))
    assert e_icp[0] < 0.1 and e_icp[1] < 5
    assert e_icp[0] < skeleton_error[0] and e_icp[1] < skeleton_error[1]
    d = icp.extrinsics.diagnostics["k1"]
    assert d["method"] == "icp" and d["icp_fitness"] > 0.3 and d["icp_inlier_rmse_mm"] < 20
    assert d["icp_frames"] >= 4
    row = icp.pairs[0]
    assert row["icp_accepted"] and not row["icp_reason"]
    assert 0 < row["icp_moved_mm"] < 200


def test_planes_refines_the_skeleton_pose(scene, skeleton_error):
    _, poses, inputs = scene
    planes = calibrate(inputs, method="planes", world="sensor")
    e = transform_error(relative_to_reference(planes, "k1"), _truth(poses))
    assert e[0] < 0.1 and e[1] < 5
    assert e[0] < skeleton_error[0] and e[1] < skeleton_error[1]
    assert planes.method == "planes"
    assert planes.extrinsics.diagnostics["k1"]["method"] == "planes"


def _icp_clouds(scene, **kw):
    """The two sensors' clouds as calibrate loads them, with the skeleton start and the truth."""
    from kinfuse.calibrate import api
    from kinfuse.calibrate.associate import associate
    from kinfuse.calibrate.skeleton import estimate_skeleton

    session, poses, inputs = scene
    if kw:
        inputs = sensor_inputs(session, poses, **kw)
    sin = {i.sensor: i for i in inputs}
    corr = associate(sin["k1"].bodies, sin["k0"].bodies)
    est = estimate_skeleton(corr, sin["k0"].bodies.joint_set)
    clouds = api._load_clouds(sin, {("k1", "k0"): corr}, lambda *a, **k: None)
    return clouds, est.T, _truth(poses)


def test_icp_self_check_refuses_a_start_far_off(scene):
    from scipy.spatial.transform import Rotation

    from kinfuse.calibrate.icp import refine_icp

    clouds, T0, truth = _icp_clouds(scene)
    good = refine_icp(clouds["k1"], clouds["k0"], T0)
    assert good.accepted and transform_error(good.T, truth)[0] < 0.1
    assert good.held_out_frames > 0
    assert good.held_out_rmse_mm[1] <= good.held_out_rmse_mm[0]  # held-out instants fit better
    # a start 25 deg off: ICP lands somewhere, and the checks refuse it, keeping the start
    off = make_transform(Rotation.from_euler("z", 25, degrees=True).as_matrix(), (0, 0, 0))
    bad_start = T0 @ off
    bad = refine_icp(clouds["k1"], clouds["k0"], bad_start)
    assert not bad.accepted and bad.reason
    np.testing.assert_allclose(bad.T, bad_start)


def test_icp_without_shared_objects_keeps_the_skeleton_or_is_no_worse(scene, skeleton_error):
    """Floor only: the paper's observation that plain ICP aligns the floor and slides on it."""
    session, poses, _ = scene
    inputs = sensor_inputs(session, poses, depth_every=30, boxes=[], person=False)
    icp = calibrate(inputs, method="icp", world="sensor")
    e = transform_error(relative_to_reference(icp, "k1"), _truth(poses))
    if icp.extrinsics.diagnostics["k1"]["method"] == "icp":
        assert e[0] <= skeleton_error[0] + 0.02 and e[1] <= skeleton_error[1] + 2
    else:
        assert any("kept the skeleton result" in w for w in icp.warnings)


def test_flying_pixels_at_a_silhouette_are_trimmed_the_floor_kept():
    intr = depth_intrinsics()
    T = look_at((-3000, 0, 1500), (0, 0, 800))
    depth = render_depth(T, intr, person_xy=(0, 0)).astype(np.int32)
    empty = render_depth(T, intr).astype(np.int32)
    person = depth != empty
    # mixed returns at the silhouette: the pixels beside the person read halfway to what is
    # behind them (the floor)
    ring = np.zeros_like(person)
    ring[:, 1:] |= person[:, :-1] & ~person[:, 1:]
    ring &= empty > 0
    left = np.zeros_like(depth)
    left[:, 1:] = depth[:, :-1]
    flying = np.where(ring, (left + empty) // 2, depth).astype(np.uint16)
    trimmed = trim_depth_edges(flying)
    far_off = ring & (np.abs(left - empty) > 300)  # mixed pixels > 150 mm off either surface
    assert far_off.sum() > 50 and not trimmed[far_off].any()  # all of them gone
    from scipy.ndimage import binary_dilation

    far = ~binary_dilation(person | (empty == 0), iterations=3)  # away from any silhouette
    assert (trimmed[far & (empty > 0)] > 0).mean() > 0.99  # the floor is not an edge


# --- bad input for ICP: one line naming the sensor, exit status 2 --------------------------------


def _mkvs(tmp_path, inputs, serials=None, depth_mode="NFOV_UNBINNED", only=None):
    from test_calibrate_synth import DATA

    from kinfuse.camera import DEPTH_MODES
    from kinfuse.io.mkv_writer import MkvWriter

    raw = (DATA / "calibration.json").read_bytes()
    for inp in inputs:
        if only is not None and inp.sensor not in only:
            continue
        serial = (serials or {}).get(inp.sensor, f"SER{inp.sensor}")
        name = serial if serials else inp.sensor
        ir = depth_mode == "PASSIVE_IR"  # an IR-only recording: no depth
        with MkvWriter(tmp_path / f"{name}.mkv", raw, serial=serial, ir=ir, imu=False,
                       depth_mode=depth_mode) as w:
            for k, (t, depth) in enumerate(inp.depth.frames()):
                if ir:
                    w.write_capture(t, ir=np.zeros(DEPTH_MODES["PASSIVE_IR"][2][::-1], np.uint16))
                else:
                    w.write_capture(t, depth=depth)
                if k >= 2:
                    break


def test_icp_with_a_missing_mkv_names_the_sensor(tmp_path, scene):
    session, _, inputs = scene
    streams = write_streams(tmp_path, session)
    _mkvs(tmp_path, inputs, only={"k0"})
    with pytest.raises(UsageError, match=r"^sensor k1: no MKV \(depth\) given for --method icp"):
        calibrate(streams + [tmp_path / "k0.mkv"], method="icp")
    with pytest.raises(UsageError, match="sensor k0: no MKV"):
        calibrate(streams, method="icp")


def test_icp_with_an_mkv_without_depth_names_the_sensor(tmp_path, scene):
    session, _, inputs = scene
    streams = write_streams(tmp_path, session)
    _mkvs(tmp_path, inputs, depth_mode="PASSIVE_IR")
    with pytest.raises(FormatError, match=r"k0\.mkv:K4A_DEPTH_MODE: sensor k0 was recorded "
                                          "without depth"):
        calibrate(streams + sorted(tmp_path.glob("*.mkv")), method="icp")


def test_icp_with_serials_that_match_no_stream_names_the_mkv(tmp_path, scene):
    session, _, inputs = scene
    streams = write_streams(tmp_path, session)
    _mkvs(tmp_path, inputs, serials={"k0": "000123", "k1": "000456"})
    with pytest.raises(UsageError, match=r"000123\.mkv: its serial 000123 matches none of the "
                                         r"body streams' sensors \(k0, k1\)"):
        calibrate(streams + sorted(tmp_path.glob("*.mkv")), method="icp")


def test_icp_bad_input_is_one_line_and_exit_2(tmp_path, scene):
    from typer.testing import CliRunner

    from kinfuse.cli.app import app

    session, _, inputs = scene
    streams = write_streams(tmp_path, session)
    _mkvs(tmp_path, inputs, only={"k0"})
    res = CliRunner().invoke(app, ["calibrate", *map(str, streams), str(tmp_path / "k0.mkv"),
                                   "--method", "icp", "-o", str(tmp_path / "ext.json")])
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and "sensor k1" in lines[0]
    assert not (tmp_path / "ext.json").exists()


def test_planes_without_shared_objects_only_the_floor_is_used(scene):
    session, poses, _ = scene
    inputs = sensor_inputs(session, poses, depth_every=30, boxes=[], person=False)  # floor only
    skel = calibrate(inputs, method="skeleton", world="sensor")
    icp = calibrate(inputs, method="planes", world="sensor")
    assert icp.extrinsics.diagnostics["k1"]["method"] == "planes-floor"
    assert any("floor alignment only" in w for w in icp.warnings)
    e_skel = transform_error(relative_to_reference(skel, "k1"), _truth(poses))
    e_icp = transform_error(relative_to_reference(icp, "k1"), _truth(poses))
    assert e_icp[0] <= e_skel[0] + 0.02 and e_icp[1] <= e_skel[1] + 2  # never worse


def test_planes_disjoint_clouds_are_rejected_and_the_start_kept():
    rng = np.random.default_rng(0)
    src = rng.uniform(0, 1000, (3000, 3))
    dst = rng.uniform(5000, 6000, (3000, 3))
    start = make_transform(np.eye(3), (10, 0, 0))
    res = refine_planes(src, dst, start, None, None)
    assert not res.accepted and res.reason
    np.testing.assert_allclose(res.T, start)


def test_floor_alignment_makes_the_floors_coincide():
    from scipy.spatial.transform import Rotation

    T_true = look_at((0, 3000, 1500), (0, 0, 0))
    W0 = look_at((-3000, 0, 1600), (0, 0, 0))  # dst = sensor 0, src = sensor 1
    up = np.array([0, 0, 1.0])
    floor_src = (T_true[:3, :3].T @ up, T_true[2, 3])  # n . p + d = 0 in the source frame
    floor_dst = (W0[:3, :3].T @ up, W0[2, 3])
    rel = invert_transform(W0) @ T_true
    off = make_transform(Rotation.from_euler("xyz", [1.0, -0.7, 2.0], degrees=True).as_matrix(),
                         (40, -30, 25))
    T = align_floors(rel @ off, floor_src, floor_dst)
    n = T[:3, :3] @ floor_src[0]
    np.testing.assert_allclose(n, floor_dst[0], atol=1e-9)
    p = np.array([[500.0, 200, 3000]])  # a source point on its floor, moved into dst
    p -= (p @ floor_src[0] + floor_src[1])[:, None] * floor_src[0]
    q = p @ T[:3, :3].T + T[:3, 3]
    assert abs(q @ floor_dst[0] + floor_dst[1])[0] < 1e-6


def test_static_depth_removes_the_moving_person_and_noise():
    intr = depth_intrinsics()
    T = look_at((-3000, 0, 1500), (0, 0, 800))
    rng = np.random.default_rng(3)
    frames = [render_depth(T, intr, person_xy=(x, 0), noise_mm=10, rng=rng)
              for x in np.linspace(-1500, 1500, 9)]
    clean = render_depth(T, intr)
    static = static_depth(frames, stride=2)
    ref = clean[::2, ::2].astype(float)
    both = (static > 0) & (ref > 0)
    assert both.mean() > 0.3
    err = np.abs(static[both] - ref[both])
    assert np.median(err) < 5  # 10 mm noise, mostly averaged out
    assert np.percentile(err, 99) < 60  # and no person left standing in it


def test_calibrate_from_mkv_files_groups_by_stem_and_uses_depth(tmp_path, scene):
    from test_calibrate_synth import DATA

    from kinfuse.io.mkv_writer import MkvWriter

    session, poses, inputs = scene
    write_streams(tmp_path, session)
    raw = (DATA / "calibration.json").read_bytes()
    for inp in inputs:
        with MkvWriter(tmp_path / f"{inp.sensor}.mkv", raw, serial=f"SER{inp.sensor}",
                       ir=False, imu=False) as w:
            for t, depth in inp.depth.frames():
                w.write_capture(t, depth=depth)
    paths = sorted(tmp_path.glob("*.mkv")) + sorted(tmp_path.glob("*.bodies.jsonl"))
    out = tmp_path / "extrinsics.json"
    r = calibrate(paths, output=out)
    assert r.method == AUTO_DEPTH_METHOD and out.exists()
    assert set(r.sensors) == {"k0", "k1"}
    assert r.floor["source"] == "depth"  # no IMU in these MKVs: up from the spines, floor by RANSAC
    W = r.extrinsics.pose("k0")
    assert W[2, 3] == pytest.approx(poses["k0"][2, 3], abs=5)  # sensor height above the floor
    rot, trans = transform_error(relative_to_reference(r, "k1"), _truth(poses))
    assert rot < 0.1 and trans < 5


def test_planes_without_depth_for_a_sensor_says_so(tmp_path, scene):
    session, _, _ = scene
    with pytest.raises(UsageError, match="sensor k0: no MKV.*--method skeleton"):
        calibrate(write_streams(tmp_path, session), method="planes")


# --- checkerboard --------------------------------------------------------------------------------


def _pinhole():
    from kinfuse.camera import Intrinsics

    return Intrinsics(640, 576, 504.0, 504.0, 319.5, 287.5, np.zeros(6), 0.0, 0.0)


def _board_image(intr, camera_to_world, board_to_world, board=(7, 5), square=60.0):
    """An IR image of a checkerboard (with a white margin) seen by a pinhole camera."""
    import cv2

    cols, rows = board[0] + 1, board[1] + 1  # squares
    px = 20
    tex = np.full(((rows + 2) * px, (cols + 2) * px), 230, np.uint8)
    for r in range(rows):
        for c in range(cols):
            if (r + c) % 2 == 0:
                tex[(r + 1) * px:(r + 2) * px, (c + 1) * px:(c + 2) * px] = 20
    # texture pixel (u, v) -> board plane point; inner corner (0, 0) is at texture (2px, 2px)
    s = square / px
    A = np.array([[s, 0, -2 * px * s], [0, s, -2 * px * s], [0, 0, 1.0]])
    cam_from_board = invert_transform(camera_to_world) @ board_to_world
    Rt = cam_from_board[:3, [0, 1, 3]]
    H = intr.K @ Rt @ A
    img = cv2.warpPerspective(tex, H, (intr.width, intr.height), flags=cv2.INTER_LINEAR,
                              borderValue=120)
    return (img.astype(np.uint16) * 8)


def test_checkerboard_recovers_the_relative_pose():
    from support import ArrayDepthSource

    from kinfuse.calibrate.bodies import SensorBodies
    from kinfuse.calibrate.sources import SensorInput
    from kinfuse.skeleton import K4ABT32

    intr = _pinhole()
    board = look_at((0, 0, 1200), (0, -1000, 1200))  # an upright board facing -y
    poses = {"a": look_at((-500, -1300, 1300), (0, 0, 1100)),
             "b": look_at((600, -1200, 1250), (0, 0, 1150))}
    inputs = []
    for name, T in poses.items():
        ir = [(k * 33333, _board_image(intr, T, board, (8, 6), 80.0)) for k in range(4)]
        inputs.append(SensorInput(name, SensorBodies.from_frames(name, K4ABT32, []),
                                  depth=ArrayDepthSource(name, [], intr, ir=ir)))
    r = calibrate(inputs, method="checkerboard", board=(8, 6), square_mm=80.0, world="sensor")
    rot, trans = transform_error(relative_to_reference(r, "b"), _truth(poses, "b", "a"))
    assert rot < 0.5 and trans < 10
    assert r.extrinsics.diagnostics["b"]["reprojection_rms_px"] < 0.5
    with pytest.raises(CalibrationError, match="no 9x6 checkerboard"):
        calibrate(inputs, method="checkerboard", board=(9, 6), square_mm=80.0, world="sensor")


def test_calibrate_from_a_capture_mcap(tmp_path, scene):
    from test_calibrate_synth import DATA

    from kinfuse.io.mcap import McapCaptureWriter
    from kinfuse.skeleton import BodyFrame

    session, poses, inputs = scene
    raw = (DATA / "calibration.json").read_bytes()
    path = tmp_path / "capture.mcap"
    with McapCaptureWriter(path) as w:
        for inp in inputs:
            w.add_sensor(inp.sensor, calibration_json=raw)
        for inp in inputs:
            t, pos, q, conf = session[inp.sensor]
            for k in range(len(t)):
                w.write_bodies(inp.sensor, BodyFrame(int(t[k]), k, np.array([1]), pos[k:k + 1],
                                                     q[k:k + 1], conf[k:k + 1]))
            for ts, depth in inp.depth.frames():
                w.write_depth(inp.sensor, ts, depth)
    r = calibrate([path], world="sensor")
    assert r.method == AUTO_DEPTH_METHOD and set(r.sensors) == {"k0", "k1"}
    rot, trans = transform_error(relative_to_reference(r, "k1"), _truth(poses))
    assert rot < 0.1 and trans < 5
