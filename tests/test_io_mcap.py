"""Capture MCAP: round trip, the layout as the mcap library and Foxglove see it, bad input."""

from __future__ import annotations

import base64

import numpy as np
import orjson
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from kinfuse.errors import FormatError
from kinfuse.io.bodies_jsonl import BodiesJsonlWriter
from kinfuse.io.mcap import (
    McapBodyReader,
    McapCaptureReader,
    McapCaptureWriter,
    mcap_sensors,
)
from kinfuse.skeleton import KINECT_V2_25, BodyFrame

OFFSETS = {"north": 800_222, "south": 5_000_000}  # device clocks differ per sensor


def body_frame(rng, i, ts, n=2, J=32):
    pos = rng.normal(0, 400, (n, J, 3)) + [0, 0, 2500]
    q = rng.normal(size=(n, J, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    conf = rng.integers(0, 4, (n, J)).astype(np.uint8)
    return BodyFrame(ts, i, np.arange(n) + 1, pos, q, conf)


def depth_image(rng, h=48, w=64):
    return rng.integers(0, 4000, (h, w)).astype(np.uint16)


@pytest.fixture
def calibration(data_dir):
    return (data_dir / "calibration.json").read_bytes()


@pytest.fixture
def capture(tmp_path, calibration):
    """Two sensors, 12 frames each, depth for north every other frame."""
    rng = np.random.default_rng(3)
    frames = {s: [] for s in OFFSETS}
    depths = []
    path = tmp_path / "session.mcap"
    with McapCaptureWriter(path, chunk_size=16_384) as w:  # several chunks, to cut between
        w.add_sensor("north", calibration, time_offset_usec=-120)
        w.add_sensor("south", None)
        for i in range(12):
            for sensor, offset in OFFSETS.items():
                f = body_frame(rng, i, offset + i * 33_333, n=i % 3)
                w.write_bodies(sensor, f)
                frames[sensor].append(f)
            if i % 2 == 0:
                d = depth_image(rng)
                w.write_depth("north", OFFSETS["north"] + i * 33_333, d)
                depths.append((OFFSETS["north"] + i * 33_333, d))
    return path, frames, depths


def assert_same_frames(got, want):
    assert len(got) == len(want)
    for a, b in zip(got, want, strict=True):
        assert (a.timestamp_usec, a.frame_id) == (b.timestamp_usec, b.frame_id)
        np.testing.assert_array_equal(a.ids, b.ids)
        np.testing.assert_allclose(a.positions_mm, b.positions_mm, atol=0.0051)
        np.testing.assert_allclose(a.quat_wxyz, b.quat_wxyz, atol=1e-6)
        np.testing.assert_array_equal(a.confidence, b.confidence)


def test_round_trip(capture, calibration):
    path, frames, depths = capture
    assert mcap_sensors(path) == ["north", "south"]
    for sensor in OFFSETS:
        with McapBodyReader(path, sensor) as r:
            got = list(r)
            assert r.info.sensor == sensor and r.info.format == "mcap"
            assert r.warnings == []
        assert_same_frames(got, frames[sensor])
    with McapBodyReader(path, "north") as r:
        assert r.info.time_offset_usec == -120
        assert r.info.frame == "depth_camera"
    with McapCaptureReader(path) as c:
        assert c.sensors == ["north", "south"]
        assert c.calibration_json("north") == calibration
        assert c.calibration_json("south") is None
        assert c.has_depth("north") and not c.has_depth("south")
        got = list(c.depth_frames("north"))
        assert list(c.depth_frames("south")) == []
    assert [t for t, _ in got] == [t for t, _ in depths]
    for (_, a), (_, b) in zip(got, depths, strict=True):
        assert a.dtype == np.uint16 and a.flags.writeable
        np.testing.assert_array_equal(a, b)
    assert not path.with_name("session.mcap.partial").exists()


def test_layout_as_the_mcap_library_reads_it(capture, tmp_path, calibration):
    path, frames, depths = capture
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        schemas = {s.name: s for s in summary.schemas.values()}
        assert {"kinfuse.BodyFrame", "foxglove.RawImage", "kinfuse.AzureKinectCalibration"} \
            <= set(schemas)
        assert all(s.encoding == "jsonschema" for s in schemas.values())
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == {"/north/bodies", "/north/calibration", "/north/depth",
                               "/south/bodies"}
        assert all(c.message_encoding == "json" for c in topics.values())
        assert summary.schemas[topics["/north/depth"].schema_id].name == "foxglove.RawImage"
        assert topics["/north/bodies"].metadata["joint_set"] == "k4abt32"
        by_topic: dict[str, list] = {}
        for _, channel, message in reader.iter_messages(log_time_order=False):
            by_topic.setdefault(channel.topic, []).append(message)

    # bodies: payload is exactly the JSONL line, log time is device time in ns
    jsonl = tmp_path / "north.bodies.jsonl"
    with BodiesJsonlWriter(jsonl, "north") as w:
        for f in frames["north"]:
            w.write(f)
    lines = jsonl.read_bytes().splitlines()[1:]
    north = by_topic["/north/bodies"]
    assert [m.data for m in north] == lines
    assert [m.log_time for m in north] == [f.timestamp_usec * 1000 for f in frames["north"]]
    assert [m.publish_time for m in north] == [m.log_time for m in north]
    # calibration: once, the factory bytes, at the sensor's first frame time (not at 0)
    (cal,) = by_topic["/north/calibration"]
    assert cal.data == calibration and cal.log_time == north[0].log_time
    # depth: foxglove.RawImage in JSON, 16UC1 little-endian, base64
    msg = orjson.loads(by_topic["/north/depth"][1].data)
    ts, d = depths[1]
    assert msg["timestamp"] == {"sec": ts // 1_000_000, "nsec": ts % 1_000_000 * 1000}
    assert (msg["width"], msg["height"], msg["encoding"], msg["step"]) == (64, 48, "16UC1", 128)
    assert base64.b64decode(msg["data"]) == d.astype("<u2").tobytes()
    assert msg["frame_id"] == "north/depth_camera"


def test_payloads_validate_against_their_schemas(capture):
    jsonschema = pytest.importorskip("jsonschema")
    path, _, _ = capture
    with open(path, "rb") as f:
        reader = make_reader(f)
        checked = set()
        for schema, _, message in reader.iter_messages(log_time_order=False):
            jsonschema.validate(orjson.loads(message.data), orjson.loads(schema.data))
            checked.add(schema.name)
    assert "kinfuse.BodyFrame" in checked and "foxglove.RawImage" in checked


def test_sensor_choice(capture, tmp_path):
    path, _, _ = capture
    with pytest.raises(FormatError, match="2 body streams \\(north, south\\)"):
        McapBodyReader(path)
    with pytest.raises(FormatError, match="no body stream for sensor 'east'"):
        McapBodyReader(path, "east")
    single = tmp_path / "one.mcap"
    rng = np.random.default_rng(0)
    with McapCaptureWriter(single) as w:
        w.add_sensor("cam", None, joint_set_=KINECT_V2_25)
        w.write_bodies("cam", body_frame(rng, 0, 10, J=25))
    with McapBodyReader(single) as r:
        assert r.info.sensor == "cam" and r.info.joint_set is KINECT_V2_25
        assert list(r)[0].positions_mm.shape == (2, 25, 3)


def test_cut_file_yields_frames_before_the_damage(capture, tmp_path):
    path, frames, _ = capture
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    with McapBodyReader(cut, "south") as r:
        got = list(r)
        warnings = r.warnings
    assert 0 < len(got) <= len(frames["south"])
    assert_same_frames(got, frames["south"][: len(got)])
    assert len(warnings) == 1 and f"read {len(got)} /south/bodies messages" in warnings[0]
    assert mcap_sensors(cut) == ["north", "south"]


def test_interrupted_writer_leaves_a_readable_partial(tmp_path, calibration):
    path = tmp_path / "live.mcap"
    rng = np.random.default_rng(1)
    writer = McapCaptureWriter(path, flush_interval_usec=500_000)
    with pytest.raises(KeyboardInterrupt), writer as w:
        w.add_sensor("cam", calibration)
        for i in range(60):  # 2 s of frames: flushed every 0.5 s of device time
            w.write_bodies("cam", body_frame(rng, i, 1_000_000 + i * 33_333))
        raise KeyboardInterrupt
    assert not path.exists()
    partial = tmp_path / "live.mcap.partial"
    with McapBodyReader(partial, "cam") as r:
        got = list(r)
        assert len(r.warnings) == 1
    assert len(got) >= 45  # everything up to the last flush, at most ~0.5 s lost
    with McapCaptureReader(partial) as c:
        assert c.calibration_json("cam") == calibration


def test_same_input_gives_the_same_bytes(tmp_path, calibration):
    def write(path):
        rng = np.random.default_rng(5)
        with McapCaptureWriter(path, flush_interval_usec=100_000) as w:
            w.add_sensor("a", calibration)
            for i in range(20):
                w.write_bodies("a", body_frame(rng, i, i * 33_333))
                w.write_depth("a", i * 33_333, depth_image(rng))
        return path.read_bytes()

    assert write(tmp_path / "1.mcap") == write(tmp_path / "2.mcap")


def test_writer_rejects_misuse(tmp_path):
    rng = np.random.default_rng(2)
    with McapCaptureWriter(tmp_path / "x.mcap") as w:
        with pytest.raises(ValueError, match="add_sensor"):
            w.write_bodies("nope", body_frame(rng, 0, 0))
        w.add_sensor("a", None)
        with pytest.raises(ValueError, match="added twice"):
            w.add_sensor("a", None)
        with pytest.raises(ValueError, match="uint16"):
            w.write_depth("a", 0, np.zeros((4, 4), np.float32))
        with pytest.raises(ValueError, match="joints"):
            w.write_bodies("a", body_frame(rng, 0, 0, J=25))
        with pytest.raises(ValueError, match="not JSON"):
            w.add_sensor("b", b"{oops")
        with pytest.raises(ValueError, match="negative"):
            w.write_bodies("a", body_frame(rng, 0, -5))


def raw_mcap(path, topic, payload: bytes, metadata=None, encoding="json"):
    """An MCAP written with the mcap library directly, to feed the reader what it must reject."""
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        schema = w.register_schema("kinfuse.BodyFrame", "jsonschema", b"{}")
        channel = w.register_channel(topic, encoding, schema, metadata or {})
        w.add_message(channel, log_time=1000, data=payload, publish_time=1000)
        w.finish()
    return path


@pytest.mark.parametrize(
    "payload, metadata, encoding, message",
    [
        (b"{not json", None, "json", "/cam/bodies message 0 (log time 1000 ns): not valid JSON"),
        (b'{"bodies": []}', None, "json", "timestamp_usec"),
        (orjson.dumps({"timestamp_usec": 1, "bodies": [
            {"body_id": 1, "joint_positions": [[0, 0, 0]] * 31}]}), None, "json", "32x"),
        (b"{}", {"joint_set": "coco17"}, "json", "unknown joint set 'coco17'"),
        (b"{}", None, "protobuf", "expected json messages"),
    ],
)
def test_bad_messages_are_rejected(tmp_path, payload, metadata, encoding, message):
    path = raw_mcap(tmp_path / "bad.mcap", "/cam/bodies", payload, metadata, encoding)
    with pytest.raises(FormatError) as e, McapBodyReader(path) as r:
        list(r)
    assert message in str(e.value)


def test_not_an_mcap(tmp_path):
    path = tmp_path / "fake.mcap"
    path.write_bytes(b"this is not an mcap file at all")
    with pytest.raises(FormatError, match="byte 0: not an MCAP file"):
        McapBodyReader(path)
    with pytest.raises(FormatError, match="file not found"):
        McapCaptureReader(tmp_path / "missing.mcap")


def test_no_body_topic(tmp_path):
    path = raw_mcap(tmp_path / "other.mcap", "/imu", b"{}")
    with pytest.raises(FormatError, match="no /<sensor>/bodies topic"):
        McapBodyReader(path)
    assert mcap_sensors(path) == []


def test_nan_joints_survive_as_dropped_joints(tmp_path):
    rng = np.random.default_rng(4)
    f = body_frame(rng, 0, 100)
    f.positions_mm[1, 3] = np.nan
    path = tmp_path / "nan.mcap"
    with McapCaptureWriter(path) as w:
        w.add_sensor("cam", None)
        w.write_bodies("cam", f)
    with McapBodyReader(path) as r:
        (back,) = list(r)
        assert r.dropped_joints == 1 and any("dropped 1 NaN" in x for x in r.warnings)
    assert back.confidence[1, 3] == 0 and np.isfinite(back.positions_mm).all()


def test_an_mcap_file_is_a_context_manager_that_closes_it(capture):
    """kinfuse.io.mcap.McapFile: the public reader the fused and inspect readers share."""
    from kinfuse.io.mcap import McapFile

    path = capture[0]
    with McapFile(path) as f:
        assert f.complete and f.sensors(kinds=("bodies",)) == list(OFFSETS)
        handle = f.file
    assert handle.closed
