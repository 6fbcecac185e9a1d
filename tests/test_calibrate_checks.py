"""calibrate's refusals and self-checks: each failure has its own message, exit status and cause.

Synthetic streams (test_calibrate_synth) altered the way real recordings go wrong: a clock offset,
a mirrored writer, two different people paired, broken tracker output, a sensor bumped mid-way.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_calibrate import _bodies, _truth
from test_calibrate_synth import make_session, write_streams
from typer.testing import CliRunner

from kinfuse.calibrate import calibrate
from kinfuse.calibrate.associate import associate
from kinfuse.calibrate.pairs import estimate_pair
from kinfuse.calibrate.selfcheck import check_loops
from kinfuse.cli.app import app
from kinfuse.errors import CalibrationError, CalibrationInputError
from kinfuse.geometry import apply_transform, make_transform, transform_error
from kinfuse.skeleton import K4ABT32


@pytest.fixture(scope="module")
def walk():
    return make_session(seconds=24, seed=31, aperiodic=True)


@pytest.fixture(scope="module")
def still():
    return make_session(seconds=12, seed=32, still=True)


def _pair(session, k1=None):
    t, p, q, c = session["k1"] if k1 is None else k1
    return _bodies("k1", t, p, q, c), _bodies("k0", *session["k0"])


def _rot_z(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


# --- item 1: degeneracy from the geometry of the fit ---------------------------------------------


def test_a_short_standing_recording_calibrates_with_per_axis_uncertainty(still):
    session, poses = still
    t, p, q, c = session["k1"]
    keep = t < 2_100_000  # 2 s of standing
    src = _bodies("k1", t[keep], p[keep], q[keep], c[keep])
    dst = _bodies("k0", *(a[keep] for a in session["k0"]))
    est, _ = estimate_pair(src, dst, "skeleton", {})
    rot, _trans = transform_error(est.T, _truth(poses, "k1"))
    assert rot < 0.5
    assert len(est.info["sigma_rot_deg_xyz"]) == 3 and len(est.info["sigma_pos_mm_xyz"]) == 3
    assert 0 < max(est.info["sigma_rot_deg_xyz"]) < 1.0


def test_joints_on_one_line_are_refused_naming_the_cause(still):
    session, _ = still
    t, p, q, c = session["k1"]
    line = [K4ABT32.index(n) for n in ("PELVIS", "SPINE_NAVEL", "SPINE_CHEST", "NECK")]
    only_spine = np.zeros_like(c)
    only_spine[:, line] = c[:, line]
    src, dst = _pair(session, (t, p, q, only_spine))
    with pytest.raises(CalibrationInputError, match="rotation about one axis is unconstrained.*"
                                                    "a line along"):
        estimate_pair(src, dst, "skeleton", {})


def test_summary_diagnostics_carry_per_axis_sigmas(tmp_path, walk):
    session, _ = walk
    r = calibrate(write_streams(tmp_path, session), method="skeleton", world="sensor")
    d = r.extrinsics.diagnostics["k1"]
    assert len(d["sigma_rot_deg_xyz"]) == 3 and len(d["sigma_trans_mm_xyz"]) == 3
    assert max(d["sigma_trans_mm_xyz"]) == pytest.approx(d["sigma_trans_mm"], rel=0.8)
    assert d["halves_rot_deg"] < 1.5  # the held-out check ran and passed


# --- item 2: a large residual says what it suspects ----------------------------------------------


@pytest.mark.parametrize("shift_usec", [1_000_000, -2_500_000])
def test_a_time_offset_is_named(walk, shift_usec):
    session, _ = walk
    t, p, q, c = session["k1"]
    src, dst = _pair(session, (t + shift_usec, p, q, c))
    with pytest.raises(CalibrationInputError) as e:
        associate(src, dst)
    s = abs(shift_usec) / 1e6
    assert f"look {s:.2f} s apart" in str(e.value) or f"look {s - 0.01:.2f}" in str(e.value) \
        or f"look {s + 0.01:.2f}" in str(e.value)
    assert "--time-offset k1=" in str(e.value)  # the option, with the sensor to give it for


def test_the_named_time_offset_fixes_the_calibration(tmp_path, walk):
    session, poses = walk
    t, p, q, c = session["k1"]
    paths = write_streams(tmp_path, dict(session, k1=(t + 1_000_000, p, q, c)))
    with pytest.raises(CalibrationInputError, match="--time-offset k1=") as e:
        calibrate(paths, world="sensor")
    offset = int(str(e.value).split("--time-offset k1=")[1].split()[0])
    assert abs(offset + 1_000_000) < 15_000
    r = calibrate(paths, world="sensor", time_offsets={"k1": offset})
    rot, trans = transform_error(r.extrinsics.pose("k1"), _truth(poses, "k1"))
    assert rot < 0.5 and trans < 40


def test_mirrored_streams_are_named(walk):
    # a moving person: one standing pose and its mirror image differ only by a rotation and a
    # left/right relabelling (a body is symmetric), so a mirrored standing stream fits rigidly
    session, _ = walk
    t, p, q, c = session["k1"]
    src, dst = _pair(session, (t, p * np.array([-1.0, 1.0, 1.0]), q, c))
    with pytest.raises(CalibrationInputError, match="look mirrored"):
        associate(src, dst)


def test_two_different_people_are_named(walk, still):
    (session, _), (other, _) = walk, still
    n = min(len(session["k0"][0]), len(other["k1"][0]))
    src = _bodies("k1", *(a[:n] for a in other["k1"]))  # k1 saw someone else, standing
    dst = _bodies("k0", *(a[:n] for a in session["k0"]))
    with pytest.raises(CalibrationInputError, match="do not move as one person.*--body"):
        associate(src, dst)


# --- item 4: self-checks -------------------------------------------------------------------------


@pytest.mark.parametrize("deg, refused", [(2.2, False), (4.0, True)])
def test_a_sensor_bumped_half_way_is_not_written_as_plain_success(tmp_path, walk, deg, refused):
    session, _ = walk
    t, p, q, c = session["k1"]
    bumped = p.copy()
    late = t > np.median(t)
    bumped[late] = apply_transform(make_transform(_rot_z(deg), [0, 0, 0]), p[late])  # k1 turned
    paths = write_streams(tmp_path, dict(session, k1=(t, bumped, q, c)))
    out = tmp_path / "extrinsics.json"
    if refused:
        with pytest.raises(CalibrationError, match="not reproducible.*did a sensor move"):
            calibrate(paths, method="skeleton", world="sensor", output=out)
        assert not out.exists()
    else:
        r = calibrate(paths, method="skeleton", world="sensor", output=out)
        assert any("halves of the time" in w for w in r.warnings)
        assert r.extrinsics.diagnostics["k1"]["warnings"]  # in the file too


def test_loop_closure_disagreement_is_refused_or_warned():
    ok = [{"src": "a", "dst": "b", "rot_deg": 0.2, "trans_mm": 10.0}]
    assert check_loops(ok) == []
    warn = [{"src": "a", "dst": "b", "rot_deg": 2.0, "trans_mm": 10.0}]
    assert "a and b" in check_loops(warn)[0]
    with pytest.raises(CalibrationError, match="one of the pairs is wrong"):
        check_loops([{"src": "a", "dst": "c", "rot_deg": 0.5, "trans_mm": 400.0}])


# --- item 7: bad input is one line, exit 2, nothing written --------------------------------------


def _cli(tmp_path, session):
    out = tmp_path / "extrinsics.json"
    res = CliRunner().invoke(app, ["calibrate", *map(str, write_streams(tmp_path, session)),
                                   "-o", str(out), "--method", "skeleton"])
    assert res.exit_code == 2, res.output
    assert len(res.output.strip().splitlines()) == 1 and "Traceback" not in res.output
    assert not out.exists()
    return res.output


def test_bad_input_all_joints_none(tmp_path, walk):
    session, _ = walk
    t, p, q, c = session["k1"]
    assert "every joint" in _cli(tmp_path, dict(session, k1=(t, p, q, np.zeros_like(c))))


def test_bad_input_nan_positions(tmp_path, walk):
    session, _ = walk
    t, p, q, c = session["k1"]
    src = _bodies("k1", t, np.full_like(p, np.nan), q, c)
    with pytest.raises(CalibrationInputError, match="NaN"):
        associate(src, _bodies("k0", *session["k0"]))
    # a few NaN joints are simply not used
    p2 = p.copy()
    p2[::7, 3] = np.nan
    est, _ = estimate_pair(_bodies("k1", t, p2, q, c), _bodies("k0", *session["k0"]),
                           "skeleton", {})
    assert np.isfinite(est.T).all()


def test_bad_input_constant_positions(tmp_path, walk):
    session, _ = walk
    t, p, q, c = session["k1"]
    frozen = np.broadcast_to(p[0], p.shape).copy()
    assert "never move" in _cli(tmp_path, dict(session, k1=(t, frozen, q, c)))
    point = np.broadcast_to(p[:, :1], p.shape).copy()  # every joint at the pelvis
    with pytest.raises(CalibrationInputError, match="within a few cm of each other"):
        estimate_pair(_bodies("k1", t, point, q, c), _bodies("k0", *session["k0"]),
                      "skeleton", {})


def test_bad_input_ten_second_offset(tmp_path, walk):
    session, _ = walk
    t, p, q, c = session["k1"]
    msg = _cli(tmp_path, dict(session, k1=(t + 10_000_000, p, q, c)))
    assert "apart" in msg and ("--time-offset" in msg)


def test_bad_input_no_co_visible_person(tmp_path, walk):
    session, _ = walk
    t, p, q, c = session["k1"]
    msg = _cli(tmp_path, dict(session, k1=(t + 100_000_000, p, q, c)))
    assert "no person is seen by both" in msg and "k1 has bodies 100.0-" in msg


def test_cli_time_offset_and_body_options(tmp_path, walk):
    session, _ = walk
    t, p, q, c = session["k1"]
    paths = [str(x) for x in write_streams(tmp_path, dict(session, k1=(t - 700_000, p, q, c)))]
    out = tmp_path / "extrinsics.json"
    res = CliRunner().invoke(app, ["calibrate", *paths, "-o", str(out), "--world", "sensor",
                                   "--time-offset", "k1=700000", "--body", "k1=1",
                                   "--body", "k0=1"])
    assert res.exit_code == 0, res.output
    assert "x/y/z of k0" in " ".join(res.output.split())  # the per-axis uncertainty in the summary
    res = CliRunner().invoke(app, ["calibrate", *paths, "-o", str(out), "--time-offset",
                                   "k1=700000", "--body", "k1=4"])
    assert res.exit_code == 2 and "no body with id 4" in res.output
    res = CliRunner().invoke(app, ["calibrate", *paths, "-o", str(out), "--time-offset", "k9=1"])
    assert res.exit_code == 2 and "unknown sensor" in res.output


def test_manual_poses_are_checked_before_writing(tmp_path):
    import json

    from kinfuse.errors import FormatError

    poses = tmp_path / "poses.json"
    out = tmp_path / "extrinsics.json"
    poses.write_text(json.dumps({"sensors": {"a": {"position_mm": [0, 0, 1.8]},
                                             "b": {"position_mm": [3, 2, 1.8]}}}))
    with pytest.raises(FormatError, match=r"sensors\.b.*not metres"):
        calibrate(poses, method="manual", output=out)
    assert not out.exists()
    poses.write_text(json.dumps({"sensors": {"a": {"position_mm": [0, 0, 1800]},
                                             "b": {"position_mm": [3000, 2000, 1800]}}}))
    r = calibrate(poses, method="manual", output=out)
    assert out.exists() and r.sensors == ["a", "b"]


def test_checkerboard_refuses_a_sensor_bumped_between_views():
    from support import ArrayDepthSource
    from test_calibrate_icp import _board_image, _pinhole
    from test_calibrate_synth import look_at

    from kinfuse.calibrate.bodies import SensorBodies
    from kinfuse.calibrate.sources import SensorInput

    intr = _pinhole()
    board = look_at((0, 0, 1200), (0, -1000, 1200))
    a = look_at((-500, -1300, 1300), (0, 0, 1100))
    b = look_at((600, -1200, 1250), (0, 0, 1150))
    b2 = look_at((600, -1200, 1250), (250, 0, 1150))  # b turned ~7 deg half way
    views = {"a": [a] * 6, "b": [b] * 3 + [b2] * 3}
    inputs = [SensorInput(n, SensorBodies.from_frames(n, K4ABT32, []), depth=ArrayDepthSource(
        n, [], intr, ir=[(k * 33333, _board_image(intr, T, board, (8, 6), 80.0))
                         for k, T in enumerate(v)])) for n, v in views.items()]
    with pytest.raises(CalibrationError, match="first and second half.*did a sensor move"):
        calibrate(inputs, method="checkerboard", board=(8, 6), square_mm=80.0, world="sensor")


# --- item 3: several people in view ---------------------------------------------------------------


def test_a_second_person_in_one_view_is_never_the_reference_person():
    from support import truth_in_sensor

    from kinfuse.calibrate.bodies import SensorBodies
    from kinfuse.calibrate.sources import SensorInput
    from kinfuse.geometry import invert_transform
    from kinfuse.record.sim.simulate import simulate

    sim = simulate("exercise2", seed=2, depth=False, seconds=10.0)
    inputs = [SensorInput(s.id, SensorBodies.from_frames(s.id, s.joint_set, sim.bodies(s.id)))
              for s in sim.sensors]
    ref = inputs[0].bodies
    assert len(ref.track_ids()) == 2  # the exerciser and the bystander only sensor0 sees
    r = calibrate(inputs, method="skeleton", world="sensor")
    used = {p[1] for row in r.pairs for p in row["body_pairs"]}
    ids, joints = truth_in_sensor(sim, ref.sensor, len(sim.truth) // 2)
    pel = ref.joint_set.pelvis_index
    for i in used:
        p = np.median(ref.positions_mm[ref.track(int(i))][:, pel], axis=0)
        assert ids[int(np.argmin(np.linalg.norm(joints[:, pel] - p, axis=1)))] != ids[-1]
    truth = invert_transform(sim.extrinsics.pose(ref.sensor)) @ sim.extrinsics.pose("sensor1")
    assert transform_error(r.extrinsics.pose("sensor1"), truth)[0] < 0.5
    # --body picks a person; the bystander is seen by sensor0 only: paired with the exerciser
    # in sensor1 they are two people, and the message says so
    bystander = (set(ref.track_ids().tolist()) - used).pop()
    with pytest.raises(CalibrationInputError, match="two different people"):
        calibrate(inputs, method="skeleton", world="sensor", body={ref.sensor: bystander})
    r2 = calibrate(inputs, method="skeleton", world="sensor", body={ref.sensor: used.pop()})
    np.testing.assert_allclose(r2.extrinsics.pose("sensor1"), r.extrinsics.pose("sensor1"))
