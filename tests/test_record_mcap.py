"""`kinfuse record --mcap`: session.mcap holds what the session's files hold (each sensor's body
stream, factory calibration and depth), dated by session.json's start: log times are its
start_time_utc plus each sensor's device time since its first capture, payloads keep device time;
`inspect` reads it and `fuse` of it gives the fused MCAP the same clock as the session's."""

from __future__ import annotations

from datetime import datetime

import numpy as np
import orjson
from mcap.reader import make_reader
from typer.testing import CliRunner

from kinfuse.cli.app import app
from kinfuse.io.bodies_jsonl import BodiesJsonlReader
from kinfuse.io.mcap import McapBodyReader, McapCaptureReader
from kinfuse.io.mkv import MkvReader

PINNED = 1765497600  # SOURCE_DATE_EPOCH, as `make sample-data` sets it: 2025-12-12


def record(tmp_path, monkeypatch, *extra):
    monkeypatch.setenv("SOURCE_DATE_EPOCH", str(PINNED))
    out = tmp_path / "session"
    res = CliRunner().invoke(app, ["--quiet", "record", "--device", "sim", "--scene", "paper",
                                   "--seconds", "2", "--depth-fps", "2", "--no-ir", "--mcap",
                                   "-o", str(out), *extra])
    assert res.exit_code == 0, res.output
    return out


def test_session_mcap_is_the_session_in_one_dated_file(tmp_path, monkeypatch):
    out = record(tmp_path, monkeypatch)
    session = orjson.loads((out / "session.json").read_bytes())
    assert session["mcap"] == "session.mcap"
    start = datetime.fromisoformat(session["start_time_utc"].replace("Z", "+00:00"))
    start_ns = int(start.timestamp()) * 10**9
    assert int(start.timestamp()) == PINNED
    with open(out / "session.mcap", "rb") as f:
        r = make_reader(f)
        clock = {m.name: dict(m.metadata) for m in r.iter_metadata()}["kinfuse.clock"]
        msgs = [(ch.topic, m.log_time, m.data) for _, ch, m in r.iter_messages(
            log_time_order=False)]
    assert clock["log_time"] == "utc" and clock["payload_time"] == "device"
    for s in session["sensors"]:
        sid, first = s["id"], s["first_timestamp_usec"]
        assert int(clock[f"device_time_usec.{sid}"]) == first  # as session.json says
        with BodiesJsonlReader(out / s["bodies"]) as r:
            jsonl = list(r)
        with McapBodyReader(out / "session.mcap", sid) as r:
            got = list(r)
        assert len(got) == len(jsonl) == s["body_frames"] > 0
        for a, b in zip(got, jsonl, strict=True):
            assert a.timestamp_usec == b.timestamp_usec
            assert np.array_equal(a.positions_mm, b.positions_mm)
        for topic, log_ns, data in msgs:
            if topic == f"/{sid}/bodies":
                t = orjson.loads(data)["timestamp_usec"]
                assert log_ns == start_ns + (t - first) * 1000
        with McapCaptureReader(out / "session.mcap") as cap, MkvReader(out / s["mkv"]) as mkv:
            depth = list(cap.depth_frames(sid))
            ref = list(mkv.depth_frames())
            assert cap.calibration_json(sid) == mkv.calibration_json
        assert len(depth) == len(ref) == s["frames"] > 0
        for (t, d), (t2, d2) in zip(depth, ref, strict=True):  # device time, the same pixels
            assert t == t2 and np.array_equal(d, d2)


def test_inspect_and_fuse_of_session_mcap(tmp_path, monkeypatch):
    out = record(tmp_path, monkeypatch)
    runner = CliRunner()
    res = runner.invoke(app, ["inspect", str(out / "session.mcap")])
    assert res.exit_code == 0, res.output
    assert "sensor0" in res.stdout and "sensor1" in res.stdout
    fused = tmp_path / "fused.mcap"
    res = runner.invoke(app, ["--quiet", "fuse", str(out / "session.mcap"), "-e",
                              str(out / "truth" / "extrinsics.json"), "-o", str(fused)])
    assert res.exit_code == 0, res.output
    with open(fused, "rb") as f:
        r = make_reader(f)
        clock = {m.name: dict(m.metadata) for m in r.iter_metadata()}["kinfuse.clock"]
        bodies = [(m.log_time, orjson.loads(m.data)) for _, _, m in r.iter_messages(
            topics=["/fused/bodies"])]
    assert clock["log_time"] == "utc" and clock["source"].endswith("session.mcap")
    session = orjson.loads((out / "session.json").read_bytes())
    first = session["sensors"][0]["first_timestamp_usec"]
    assert bodies and all(t == PINNED * 10**9 + (m["timestamp_usec"] - first) * 1000
                          for t, m in bodies)


def test_force_replaces_the_session_mcap_and_without_the_flag_there_is_none(tmp_path,
                                                                           monkeypatch):
    out = record(tmp_path, monkeypatch)
    monkeypatch.setenv("SOURCE_DATE_EPOCH", str(PINNED))
    res = CliRunner().invoke(app, ["--quiet", "record", "--device", "sim", "--scene", "paper",
                                   "--seconds", "1", "--no-depth", "--force", "-o", str(out)])
    assert res.exit_code == 0, res.output
    assert not (out / "session.mcap").exists()
    assert "mcap" not in orjson.loads((out / "session.json").read_bytes())
