"""`kinfuse calibrate` on the command line: summary table, files written or not, exit status."""

from __future__ import annotations

import json

import numpy as np
from test_calibrate_synth import make_session, write_streams
from typer.testing import CliRunner

from kinfuse.cli.app import app
from kinfuse.io.extrinsics import read_extrinsics


def test_cli_writes_extrinsics_report_and_table(tmp_path):
    session, _ = make_session(seconds=20, n_sensors=3, seed=21)
    paths = [str(p) for p in write_streams(tmp_path, session)]
    out, png = tmp_path / "extrinsics.json", tmp_path / "calib.png"
    res = CliRunner().invoke(app, ["calibrate", *paths, "-o", str(out), "--report", str(png),
                                   "--reference", "k1"])
    assert res.exit_code == 0, res.output
    for s in ("k0", "k1", "k2", "skeleton", "reference"):
        assert s in res.output
    assert max(len(line) for line in res.stdout.splitlines()) <= 80  # fits a piped terminal
    ext = read_extrinsics(out)
    assert ext.world["reference"] == "k1" and ext.world["frame"] == "floor"
    assert ext.diagnostics["k0"]["method"] == "skeleton"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20000


def test_cli_bad_input_is_one_error_line_and_no_file(tmp_path):
    session, _ = make_session(seconds=10, seed=22)
    t, pos, q, conf = session["k1"]
    session["k1"] = (t - 700_000, pos, q, conf)  # k1's clock is 0.7 s behind
    paths = [str(p) for p in write_streams(tmp_path, session)]
    out = tmp_path / "extrinsics.json"
    res = CliRunner().invoke(app, ["calibrate", *paths, "-o", str(out)])
    assert res.exit_code == 2
    assert "error:" in res.output and "look 0.70 s apart" in res.output
    assert len(res.output.strip().splitlines()) == 1
    assert "Traceback" not in res.output
    assert not out.exists()
    res = CliRunner().invoke(app, ["calibrate", *paths, "-o", str(out), "--method", "nope"])
    assert res.exit_code == 2 and "unknown method" in res.output


def test_cli_manual_poses(tmp_path):
    poses = tmp_path / "poses.json"
    poses.write_text(json.dumps({"sensors": {
        "left": {"position_mm": [0, 0, 1800], "pitch_deg": -15},
        "right": {"position_mm": [3000, 2000, 1800], "yaw_deg": -120, "pitch_deg": -15}}}))
    out = tmp_path / "extrinsics.json"
    res = CliRunner().invoke(app, ["calibrate", str(poses), "-o", str(out), "-m", "manual"])
    assert res.exit_code == 0, res.output
    ext = read_extrinsics(out)
    np.testing.assert_allclose(ext.pose("right")[:3, 3], [3000, 2000, 1800])
    assert ext.diagnostics["left"]["method"] == "manual"


def test_cli_calibrates_a_recorded_session_directory(tmp_path):
    from kinfuse.geometry import invert_transform, transform_error
    from kinfuse.record.session import record_session
    from kinfuse.record.sim.backend import SimBackend

    session = tmp_path / "session"
    record_session(SimBackend("paper", seed=1, seconds=8.0, depth=True, depth_fps=1.0,
                              ir=False), session)
    out = tmp_path / "extrinsics.json"
    res = CliRunner().invoke(app, ["calibrate", str(session), "-o", str(out), "--world",
                                   "sensor"])
    assert res.exit_code == 0, res.output
    ext = read_extrinsics(out)
    assert set(ext.sensors) == {"sensor0", "sensor1"}
    from kinfuse.calibrate.api import AUTO_DEPTH_METHOD

    assert ext.diagnostics["sensor1"]["method"] == AUTO_DEPTH_METHOD  # the MKVs' depth was used
    assert ext.diagnostics["sensor1"]["icp_frames"] >= 4
    truth = read_extrinsics(session / "truth" / "extrinsics.json")
    rot, trans = transform_error(ext.pose("sensor1"),
                                 invert_transform(truth.pose("sensor0")) @ truth.pose("sensor1"))
    assert rot < 0.3 and trans < 30  # 8 s only
    assert "session directory" in CliRunner().invoke(app, ["calibrate", "--help"]).output
    # a directory that is not a session: one error line, exit status 2
    empty = tmp_path / "nothing"
    empty.mkdir()
    res = CliRunner().invoke(app, ["calibrate", str(empty), "-o", str(tmp_path / "x.json")])
    assert res.exit_code == 2 and "without session.json" in res.output
    assert "Traceback" not in res.output


def test_a_session_recorded_without_depth_calibrates_with_the_default_method(tmp_path):
    # the README's order: `kinfuse record --device sim --scene paper -s 5 --no-depth -o
    # sim_session`, then calibrate it as recorded; its MKVs keep the depth mode's tag and an
    # empty DEPTH track, so auto must see that there are no depth frames and use the skeletons
    session, out = tmp_path / "sim_session", tmp_path / "extrinsics.json"
    res = CliRunner().invoke(app, ["record", "--device", "sim", "--scene", "paper", "-s", "5",
                                   "--no-depth", "-o", str(session)])
    assert res.exit_code == 0, res.output
    res = CliRunner().invoke(app, ["calibrate", str(session), "-o", str(out)])
    assert res.exit_code == 0, res.output
    assert read_extrinsics(out).diagnostics["sensor1"]["method"] == "skeleton"
    # asked for by name, a depth method says before the work that there is no depth
    res = CliRunner().invoke(app, ["calibrate", str(session), "-o", str(out), "-m", "planes"])
    assert res.exit_code == 2 and "no depth frames" in res.output
