"""The fused MCAP's clock: UTC log times from the session's wall-clock start (session.json, else
the sensor's MKV), device time kept in the payload; bare body streams keep device time and the
metadata says so. The header names its profile."""

from __future__ import annotations

import shutil
from datetime import datetime, timezone
from pathlib import Path

import orjson
from mcap.reader import make_reader

from kinfuse.fuse import fuse_streams

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data"
TRUE_EXT = SAMPLE / "truth" / "extrinsics.json"


def read(path):
    with open(path, "rb") as f:
        r = make_reader(f)
        header = r.get_header()
        meta = {m.name: m.metadata for m in r.iter_metadata()}
        msgs = [(ch.topic, m.log_time, orjson.loads(m.data))
                for _, ch, m in r.iter_messages(topics=["/fused/bodies", "/fused/scene"])]
    return header, meta, msgs


def fuse_to_mcap(streams, out):
    fuse_streams([str(s) for s in streams], TRUE_EXT, str(out))
    return read(out)


def test_session_start_gives_utc_log_times_and_device_payloads(tmp_path):
    header, meta, msgs = fuse_to_mcap(sorted(SAMPLE.glob("*.bodies.jsonl")), tmp_path / "f.mcap")
    assert header.profile == "kinfuse" and header.library == "kinfuse"
    session = orjson.loads((SAMPLE / "session.json").read_bytes())
    start = datetime.fromisoformat(session["start_time_utc"].replace("Z", "+00:00"))
    first_device = min(s["first_timestamp_usec"] for s in session["sensors"])
    clock = meta["kinfuse.clock"]
    assert clock["log_time"] == "utc" and clock["payload_time"] == "device"
    bodies = [(t, m) for topic, t, m in msgs if topic == "/fused/bodies"]
    for log_ns, m in bodies:
        assert m["timestamp_usec"] < 60_000_000  # the payload keeps device time
        assert log_ns == int(start.timestamp() * 1e9) + (m["timestamp_usec"] - first_device) * 1000
    day = datetime.fromtimestamp(bodies[0][0] / 1e9, tz=timezone.utc).date()
    assert day == start.date()  # in the session's real date, not 1970
    scene = next(m for topic, _, m in msgs if topic == "/fused/scene" and m["entities"])
    stamp = scene["entities"][0]["timestamp"]
    assert abs(stamp["sec"] - start.timestamp()) < 60  # the Foxglove messages on the same clock


def test_bare_body_streams_keep_device_time_and_say_so(tmp_path):
    bare = tmp_path / "bare"
    bare.mkdir()
    streams = [shutil.copy(p, bare / p.name) for p in sorted(SAMPLE.glob("*.bodies.jsonl"))]
    header, meta, msgs = fuse_to_mcap(streams, tmp_path / "f.mcap")
    assert header.profile == "kinfuse"
    assert meta["kinfuse.clock"]["log_time"] == "device"
    for topic, log_ns, m in msgs:
        if topic == "/fused/bodies":
            assert log_ns == m["timestamp_usec"] * 1000


def test_an_mkv_start_time_gives_the_clock(tmp_path, data_dir):
    """No session.json, but the sensor's k4arecorder MKV beside its stream: its DateUTC is the
    wall-clock time of its first block (K4A_START_OFFSET_NS)."""
    import av

    d = tmp_path / "rec"
    d.mkdir()
    streams = [shutil.copy(p, d / p.name) for p in sorted(SAMPLE.glob("*.bodies.jsonl"))]
    shutil.copy(data_dir / "recording.mkv", d / "sensor0.mkv")
    with av.open(str(d / "sensor0.mkv")) as c:
        md = dict(c.metadata)
    start = datetime.fromisoformat(md["creation_time"].replace("Z", "+00:00"))
    offset_usec = int(md["K4A_START_OFFSET_NS"]) // 1000
    _, meta, msgs = fuse_to_mcap(streams, tmp_path / "f.mcap")
    assert meta["kinfuse.clock"]["log_time"] == "utc"
    assert meta["kinfuse.clock"]["source"].endswith("sensor0.mkv")
    log_ns, m = next((t, m) for topic, t, m in msgs if topic == "/fused/bodies")
    assert log_ns == int(start.timestamp() * 1e9) + (m["timestamp_usec"] - offset_usec) * 1000


def test_a_capture_mcap_names_its_profile_too(tmp_path):
    """The capture MCAP (record's other output format) carries the same custom profile."""
    from kinfuse.io.bodies_jsonl import BodiesJsonlReader
    from kinfuse.io.mcap import McapCaptureWriter

    path = tmp_path / "c.mcap"
    with BodiesJsonlReader(SAMPLE / "sensor0.bodies.jsonl") as r, McapCaptureWriter(path) as w:
        w.add_sensor("sensor0", None)
        w.write_bodies("sensor0", next(iter(r)))
    with open(path, "rb") as f:
        assert make_reader(f).get_header().profile == "kinfuse"
