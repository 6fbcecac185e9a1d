"""MKV playback through the session writer: the real recording, synthetic recordings with the
fake body tracking library, time-merging of several files, stops and bad input."""

import numpy as np
import orjson
import pytest
from fake_pyk4a import build_fake_k4abt

from kinfuse.errors import FormatError, UsageError
from kinfuse.inspect.summary import summarize_mkv
from kinfuse.io.bodies_jsonl import BodiesJsonlReader
from kinfuse.io.mkv import MkvReader
from kinfuse.io.mkv_writer import MkvWriter
from kinfuse.record.k4abt import K4abtSdk
from kinfuse.record.playback import PlaybackBackend
from kinfuse.record.session import record_session

SHAPE = (288, 320)


@pytest.fixture(autouse=True)
def no_real_sdk(monkeypatch, tmp_path):
    monkeypatch.setenv("KINFUSE_K4ABT_LIB", str(tmp_path / "missing.so"))


@pytest.fixture(scope="module")
def sdk(tmp_path_factory):
    lib = build_fake_k4abt(tmp_path_factory.mktemp("k4abt"))
    if lib is None:
        pytest.skip("no C compiler to build the fake body tracking library")
    return K4abtSdk(str(lib), str(lib))


def make_recording(path, calibration, serial, n=6, start_usec=500_000, sync="STANDALONE", step=33_333,
                   missing=()):
    """n captures `step` apart at a 30 fps device; the ones in `missing` are not written."""
    with MkvWriter(path, calibration, serial, depth_mode="NFOV_2X2BINNED", fps=30, ir=True, imu=True,
                   wired_sync_mode=sync, start_offset_ns=start_usec * 1000) as w:
        for k in range(n):
            if k in missing:
                continue
            ts = start_usec + k * step
            depth = np.full(SHAPE, 1200, np.uint16)
            depth[0, :3] = (k % 4, 7, 40 + k)
            w.write_capture(ts, depth, np.full(SHAPE, 100 + k, np.uint16))
            w.write_imu(np.array([[ts * 1000.0, 0, 0, -9.8, ts * 1000.0, 0, 0, 0],
                                  [(ts + 600) * 1000.0, 0, 0, -9.8, (ts + 600) * 1000.0, 0, 0, 0]]))
    return path


def test_real_recording_replays_depth_ir_imu(tmp_path, data_dir):
    src = data_dir / "recording.mkv"
    out = tmp_path / "s"
    summary = record_session(PlaybackBackend([src]), out)
    sid = "recording"  # the input's name, not its serial (001514394512)
    assert summary.sensors[sid]["frames"] == 1
    assert any("no body tracking" in n for n in summary.notes)
    assert any("colour track (MJPG_720P) not copied" in n for n in summary.notes)
    with MkvReader(src) as a, MkvReader(out / f"{sid}.mkv") as b:
        (ta, da, ia), = list(a.captures())
        (tb, db, ib), = list(b.captures())
        assert ta == tb and (da == db).all() and (ia == ib).all()
        assert b.calibration_json == a.calibration_json and b.serial == a.serial
        assert b.start_offset_usec == a.start_offset_usec
        np.testing.assert_allclose(b.imu_samples(), a.imu_samples(), rtol=1e-6)
    doc = orjson.loads((out / "session.json").read_bytes())
    assert doc["device_backend"] == "playback" and doc["recordings"] == [str(src)]
    assert doc["sensors"][0]["fps"] == 5 and doc["sensors"][0]["bodies"] is None


def test_offline_body_tracking_over_two_files(tmp_path, data_dir, sdk):
    calib = (data_dir / "calibration.json").read_bytes()
    a = make_recording(tmp_path / "a.mkv", calib, "SA", n=6, start_usec=500_000, sync="MASTER")
    b = make_recording(tmp_path / "b.mkv", calib, "SB", n=5, start_usec=9_000_000, sync="SUBORDINATE")
    backend = PlaybackBackend([a, b], k4abt_sdk=sdk)
    order = []
    with backend:
        for cap in backend.captures(lambda: False):
            if cap.depth is not None:
                order.append((cap.sensor, cap.timestamp_usec))
    # merged by time since each file's own start, not by raw device time
    assert order[:4] == [("a", 500_000), ("b", 9_000_000), ("a", 533_333), ("b", 9_033_333)]

    out = tmp_path / "s"
    summary = record_session(PlaybackBackend([a, b], k4abt_sdk=sdk), out)
    for sid, n in (("a", 6), ("b", 5)):
        with BodiesJsonlReader(out / f"{sid}.bodies.jsonl") as r:
            frames = list(r)
        assert len(frames) == n  # offline: every capture tracked
        assert [f.n_bodies for f in frames] == [k % 4 for k in range(n)]
        assert frames[3].positions_mm[2, 4, 0] == 2004.0  # body 2, joint 4 by the fake's formula
        assert summary.sensors[sid]["imu_samples"] == 2 * n
    doc = orjson.loads((out / "session.json").read_bytes())
    assert [s["wired_sync_mode"] for s in doc["sensors"]] == ["MASTER", "SUBORDINATE"]
    assert doc["body_tracking"] is True


def test_stop_flag_and_dropped_frames(tmp_path, data_dir):
    calib = (data_dir / "calibration.json").read_bytes()
    a = make_recording(tmp_path / "a.mkv", calib, "SA", n=10, missing={2, 4, 5})
    count = {"n": 0}

    def stop():
        count["n"] += 1
        return count["n"] > 4

    summary = record_session(PlaybackBackend([a]), tmp_path / "s", stop=stop)
    assert summary.interrupted and summary.sensors["a"]["frames"] == 4  # frames 0, 1, 3, 6
    assert summary.sensors["a"]["dropped"] == 3
    full = record_session(PlaybackBackend([a]), tmp_path / "t")
    assert full.sensors["a"]["dropped"] == 3  # and what inspect says of the same file
    assert summarize_mkv(a)["dropped_frames"] == 3


def test_a_sparse_cadence_is_not_a_drop(tmp_path, data_dir):
    """A 30 fps device recorded at one depth frame a second: no drops, as `kinfuse inspect`
    says; a real gap still counts against that cadence."""
    calib = (data_dir / "calibration.json").read_bytes()
    a = make_recording(tmp_path / "a.mkv", calib, "SA", n=8, step=1_000_000, missing={5})
    summary = record_session(PlaybackBackend([a]), tmp_path / "s")
    assert summary.sensors["a"]["frames"] == 7
    assert summary.sensors["a"]["dropped"] == summarize_mkv(a)["dropped_frames"] == 1


def test_outputs_are_named_by_the_inputs_sensor_names(tmp_path, data_dir):
    calib = (data_dir / "calibration.json").read_bytes()
    left = make_recording(tmp_path / "left.mkv", calib, "SA")
    rec = tmp_path / "rec"
    rec.mkdir()
    other = make_recording(rec / "cam-2.mkv", calib, "SB")
    (rec / "session.json").write_bytes(orjson.dumps(
        {"kinfuse": "session", "sensors": [{"id": "kitchen", "mkv": "cam-2.mkv"}]}))
    summary = record_session(PlaybackBackend([left, other]), tmp_path / "s")
    assert set(summary.sensors) == {"left", "kitchen"}  # file stem; id from the session.json
    assert (tmp_path / "s" / "kitchen.mkv").is_file() and (tmp_path / "s" / "left.mkv").is_file()
    # the same stem twice: the serials tell them apart
    twin = tmp_path / "twin"
    twin.mkdir()
    same = make_recording(twin / "left.mkv", calib, "SB")
    summary = record_session(PlaybackBackend([left, same]), tmp_path / "u")
    assert set(summary.sensors) == {"SA", "SB"}


def test_bad_input(tmp_path, data_dir):
    with pytest.raises(UsageError, match="at least one"):
        PlaybackBackend([])
    with pytest.raises(FormatError, match="file not found"):
        with PlaybackBackend([tmp_path / "nope.mkv"]):
            pass
    src = data_dir / "recording.mkv"
    with pytest.raises(UsageError, match="twice"):
        PlaybackBackend([src, src])


def test_replaying_sample_data_reports_what_inspect_reports(tmp_path):
    """`kinfuse record --from sensor0.mkv --from sensor1.mkv`: per sensor (named as in the
    session) the frames, 0 dropped and the fps that `kinfuse inspect` gives for the same files."""
    from pathlib import Path

    from typer.testing import CliRunner

    from kinfuse.cli.app import app

    sample = Path(__file__).parents[1] / "sample_data"
    result = CliRunner().invoke(app, ["record", "--device", "playback", "-o", str(tmp_path / "r"),
                                      "--from", str(sample / "sensor0.mkv"),
                                      "--from", str(sample / "sensor1.mkv")],
                                env={"COLUMNS": "80"})
    assert result.exit_code == 0, result.output
    assert "…" not in result.stdout  # no column cut at 80 columns
    for sensor in ("sensor0", "sensor1"):
        facts = summarize_mkv(sample / f"{sensor}.mkv")
        row = next(line.split() for line in result.stdout.splitlines()
                   if line.split()[:1] == [sensor])
        fps, frames, drop = row[2:5] if row[1] == "master" else row[3:6]  # "sub +160us"
        assert float(fps) == facts["mean_fps"] and int(frames) == facts["frames"]
        assert int(drop) == facts["dropped_frames"] == 0


def test_the_summary_table_fits_80_columns_with_serials():
    """Every column whole at 80 columns, even when sensors are named by 12-digit serials."""
    from rich.console import Console

    from kinfuse.cli.record_cmd import _stats_table

    s = {"frames": 18000, "dropped": 145, "bodies_seen": 12, "body_tracking": True,
         "mkv_bytes": 4.5e9, "bodies_bytes": 2e8, "duration_s": 600.0, "body_frames": 18000}
    stats = {"900000000000": dict(s), "900001000000": dict(s)}
    roles = {"900000000000": "master", "900001000000": "sub +160us"}
    console = Console(width=80, record=True)
    console.print(_stats_table(stats, roles, "session /tmp/s", final=True))
    text = console.export_text()
    assert "…" not in text and all(len(line) <= 80 for line in text.splitlines())
    for word in ("sensor", "sync", "fps", "frames", "drop", "bodies", "body fr", "MB",
                 "900001000000", "sub +160us", "4700.0"):
        assert word in text
