"""The capture MCAP's clock: with the session's wall-clock start, log times are that start plus
each sensor's device time since its first frame (Foxglove shows the recording's date), payloads
keep device time, the metadata says so; readers go by file order and payload device time, and
`kinfuse inspect` / `kinfuse fuse` on such a capture still work (the fused MCAP takes its clock
from the capture)."""

from __future__ import annotations

import json
from datetime import datetime, timezone
from pathlib import Path

import orjson
from mcap.reader import make_reader
from typer.testing import CliRunner

from kinfuse.cli.app import app
from kinfuse.io.bodies_jsonl import BodiesJsonlReader
from kinfuse.io.mcap import McapBodyReader, McapCaptureReader, McapCaptureWriter

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data"
START = "2026-03-14T09:26:53.589Z"
START_NS = int(datetime(2026, 3, 14, 9, 26, 53, tzinfo=timezone.utc).timestamp()) * 10**9 \
    + 589_000_000
SHIFT = {"sensor0": 0, "sensor1": 7_000_000}  # another device clock: 7 s later since power-on


def sample_frames(sensor: str, n: int = 90):
    with BodiesJsonlReader(SAMPLE / f"{sensor}.bodies.jsonl") as r:
        frames = []
        for f in r:
            f.timestamp_usec += SHIFT[sensor]
            frames.append(f)
            if len(frames) == n:
                return frames
    return frames


def write_capture(path, start=START, depth=True):
    frames = {s: sample_frames(s) for s in SHIFT}
    calibration = (SAMPLE.parent / "tests" / "data" / "calibration.json").read_bytes()
    with McapCaptureWriter(path, start_time_utc=start, clock_source="session.json") as w:
        for s in SHIFT:
            w.add_sensor(s, calibration)
        for i in range(len(frames["sensor0"])):
            for s in SHIFT:
                w.write_bodies(s, frames[s][i])
            if depth and i % 30 == 0:
                import numpy as np

                w.write_depth("sensor0", frames["sensor0"][i].timestamp_usec,
                              np.full((4, 6), 1500 + i, np.uint16))
    return frames


def read_all(path):
    with open(path, "rb") as f:
        r = make_reader(f)
        meta = {m.name: dict(m.metadata) for m in r.iter_metadata()}
        msgs = [(ch.topic, m.log_time, m.publish_time, orjson.loads(m.data))
                for _, ch, m in r.iter_messages(log_time_order=False)]
    return meta, msgs


def test_log_times_in_the_session_date_payloads_in_device_time(tmp_path):
    path = tmp_path / "capture.mcap"
    frames = write_capture(path)
    meta, msgs = read_all(path)
    clock = meta["kinfuse.clock"]
    assert clock["log_time"] == "utc" and clock["payload_time"] == "device"
    assert clock["source"] == "session.json"
    assert clock["utc_at_device_time"] == "2026-03-14T09:26:53.589000Z"
    for s in SHIFT:  # each sensor's clock starts at its own first frame
        assert int(clock[f"device_time_usec.{s}"]) == frames[s][0].timestamp_usec
    start_ns = START_NS
    for s in SHIFT:
        first = frames[s][0].timestamp_usec
        bodies = [(t, p, m) for topic, t, p, m in msgs if topic == f"/{s}/bodies"]
        assert [m["timestamp_usec"] for _, _, m in bodies] == [f.timestamp_usec
                                                               for f in frames[s]]
        for log_ns, pub_ns, m in bodies:
            assert log_ns == pub_ns == start_ns + (m["timestamp_usec"] - first) * 1000
        day = datetime.fromtimestamp(bodies[0][0] / 1e9, tz=timezone.utc).date()
        assert str(day) == "2026-03-14"  # not 1970
        calibration = [t for topic, t, _, _ in msgs if topic == f"/{s}/calibration"]
        assert calibration == [start_ns]  # at the sensor's first frame, on the same clock
    depth = [(t, m) for topic, t, _, m in msgs if topic == "/sensor0/depth"]
    assert depth and all(
        t == start_ns + (m["timestamp"]["sec"] * 10**6 + m["timestamp"]["nsec"] // 1000
                         - frames["sensor0"][0].timestamp_usec) * 1000 for t, m in depth)
    assert depth[0][1]["timestamp"]["sec"] < 100  # the RawImage keeps device time too


def test_readers_get_the_device_times_back(tmp_path):
    path = tmp_path / "capture.mcap"
    frames = write_capture(path)
    for s in SHIFT:
        with McapBodyReader(path, s) as r:
            got = list(r)
        assert [f.timestamp_usec for f in got] == [f.timestamp_usec for f in frames[s]]
    with McapCaptureReader(path) as r:
        stamps = [t for t, _ in r.depth_frames("sensor0")]
    assert stamps == [frames["sensor0"][i].timestamp_usec for i in (0, 30, 60)]


def test_without_a_start_log_time_is_device_time_and_the_metadata_says_so(tmp_path):
    path = tmp_path / "capture.mcap"
    frames = write_capture(path, start=None, depth=False)
    meta, msgs = read_all(path)
    assert meta["kinfuse.clock"]["log_time"] == "device"
    bodies = [(t, m) for topic, t, _, m in msgs if topic == "/sensor1/bodies"]
    assert [t for t, _ in bodies] == [f.timestamp_usec * 1000 for f in frames["sensor1"]]


def test_inspect_and_fuse_of_a_capture_with_a_clock(tmp_path):
    path = tmp_path / "capture.mcap"
    frames = write_capture(path)
    ext = tmp_path / "extrinsics.json"
    doc = json.loads((SAMPLE / "truth" / "extrinsics.json").read_text())
    ext.write_text(json.dumps(doc))
    runner = CliRunner()
    res = runner.invoke(app, ["inspect", "--json", str(path)])
    assert res.exit_code == 0, res.output
    infos = [json.loads(line) for line in res.stdout.splitlines()]  # one line per stream
    assert sorted(i["sensor"] for i in infos) == ["sensor0", "sensor1"]
    assert [i["frames"] for i in infos] == [90, 90]
    out = tmp_path / "fused.mcap"
    res = runner.invoke(app, ["--quiet", "fuse", str(path), "-e", str(ext), "-o", str(out),
                              "--time-offset", f"sensor1=-{SHIFT['sensor1']}"])
    assert res.exit_code == 0, res.output
    meta, msgs = read_all(out)
    clock = meta["kinfuse.clock"]
    assert clock["log_time"] == "utc" and clock["source"] == str(path)
    bodies = [(t, m) for topic, t, _, m in msgs if topic == "/fused/bodies"]
    assert len(bodies) > 60
    first = frames["sensor0"][0].timestamp_usec
    start_ns = START_NS
    for log_ns, m in bodies:  # the master clock (sensor0's) from the capture's own start
        assert log_ns == start_ns + (m["timestamp_usec"] - first) * 1000
    # the same frames as JSONL body streams fuse to the same people at the same device times
    from kinfuse.io.bodies_jsonl import BodiesJsonlWriter

    streams = []
    for s in SHIFT:
        streams.append(str(tmp_path / f"{s}.bodies.jsonl"))
        with BodiesJsonlWriter(streams[-1], s) as w:
            for f in frames[s]:
                w.write(f)
    ref = tmp_path / "ref.jsonl"
    res = runner.invoke(app, ["--quiet", "fuse", *streams, "-e", str(ext), "-o", str(ref),
                              "--time-offset", f"sensor1=-{SHIFT['sensor1']}"])
    assert res.exit_code == 0, res.output
    expected = [orjson.loads(line) for line in ref.read_bytes().splitlines()[1:]]
    assert [m for _, m in bodies] == expected
