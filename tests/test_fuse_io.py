"""Fused output files (MCAP for Foxglove, JSONL on stdout), capture MCAP input, the CLI."""

from __future__ import annotations

import json

import numpy as np
import orjson
import pytest
from synthetic import make_rig, write_session
from typer.testing import CliRunner

from kinfuse.cli.app import app
from kinfuse.fuse import fuse_streams
from kinfuse.io import open_stream
from kinfuse.io.fused import FusedFrame, FusedReader, frame_line, frame_record
from kinfuse.io.mcap import McapCaptureWriter


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    d = tmp_path_factory.mktemp("synth_io")
    paths = write_session(make_rig(2, 2, seed=5, room_mm=6000.0, fov_deg=110.0), d, 3.0)
    return d, paths, d / "truth" / "extrinsics.json"


@pytest.mark.parametrize("conf_dtype", [np.uint8, np.int64, np.float64, bool])
def test_fused_line_is_the_frame_record_as_json(conf_dtype):
    rng = np.random.default_rng(1)
    P, J = 4, 32
    pos = rng.normal(0, 2000, (P, J, 3))
    pos[0, 3] = np.nan
    pos[1, 4] = -0.0
    quat = rng.normal(size=(P, J, 4))
    conf = rng.integers(0, 4, (P, J)).astype(conf_dtype)
    frame = FusedFrame(123, np.array([5, 1, 9, 2]), pos, quat, conf[:, ::-1],
                       [[("a", 1, False)], [("a", 2, True), ("b", 7, False)], [("b\"x", 3, False)],
                        [("a", 4, False)]], np.array([True, False, True, True]),
                       np.array([False, True, False, False]))
    line = frame_line(frame)
    assert line == orjson.dumps(frame_record(frame), option=orjson.OPT_SERIALIZE_NUMPY) + b"\n"
    back = orjson.loads(line)["bodies"]
    assert back[1]["sources"][0] == {"sensor": "a", "body_id": 2, "relabelled": True}
    assert back[0]["joint_confidences"] == conf[0, ::-1].astype(int).tolist()


def test_mcap_output_for_foxglove(session, tmp_path):
    from mcap.reader import make_reader

    _, paths, ext = session
    out = tmp_path / "fused.mcap"
    summary = fuse_streams(paths, ext, out, with_inputs=True)
    jsonschema = pytest.importorskip("jsonschema")
    counts, schemas = {}, {}
    with open(out, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            schemas[channel.topic] = schema.name
            payload = orjson.loads(message.data)
            if counts[channel.topic] % 15 == 1:  # a sample: validating everything is slow
                jsonschema.validate(payload, orjson.loads(schema.data))
            if channel.topic == "/fused/scene" and payload["entities"]:
                entity = payload["entities"][0]
                assert entity["frame_id"] == "world" and entity["spheres"]
                z = [s["pose"]["position"]["z"] for s in entity["spheres"]]
                assert -0.2 < min(z) < 0.3 and 1.3 < max(z) < 2.0  # metres, a standing person
                assert len(entity["lines"][0]["points"]) % 2 == 0  # a line list of bones
            if channel.topic == "/world/sensors":
                tf = payload["transforms"]
                assert [t["child_frame_id"] for t in tf] == ["s0", "s1"]
    assert schemas["/fused/scene"] == "foxglove.SceneUpdate"
    assert schemas["/world/sensors"] == "foxglove.FrameTransforms"
    assert counts["/fused/bodies"] == counts["/fused/scene"] == summary.frames
    assert counts["/world/sensors"] == 1
    assert {"/inputs/s0/bodies", "/inputs/s1/scene"} <= set(counts)
    # The fused bodies in the MCAP are the JSONL frames.
    fuse_streams(paths, ext, tmp_path / "fused.jsonl")
    with FusedReader(out) as a, FusedReader(tmp_path / "fused.jsonl") as b:
        fa, fb = list(a), list(b)
        assert a.info.sensors == ["s0", "s1"]
    assert len(fa) == len(fb)
    assert all(np.array_equal(x.positions_mm, y.positions_mm) for x, y in zip(fa, fb, strict=True))


def test_capture_mcap_with_several_sensors_is_one_input(session, tmp_path):
    _, paths, ext = session
    cap = tmp_path / "capture.mcap"
    with McapCaptureWriter(cap) as w:
        streams = [open_stream(p) for p in paths]
        for s in streams:
            w.add_sensor(s.info.sensor, time_offset_usec=s.info.time_offset_usec)
        for frames in zip(*streams, strict=True):
            for s, f in zip(streams, frames, strict=True):
                w.write_bodies(s.info.sensor, f)
        for s in streams:
            s.close()
    a = fuse_streams([cap], ext, tmp_path / "from_mcap.jsonl")
    b = fuse_streams(paths, ext, tmp_path / "from_jsonl.jsonl")
    assert a.frames == b.frames and a.people == b.people
    assert a.person_frames == b.person_frames and a.multi_source_person_frames > 0


def test_cli_to_stdout_and_file(session, tmp_path):
    d, paths, ext = session
    runner = CliRunner()
    res = runner.invoke(app, ["fuse", *map(str, paths), "-e", str(ext)])
    assert res.exit_code == 0, res.output
    lines = [json.loads(x) for x in res.stdout.splitlines() if x.startswith("{")]
    assert lines[0]["kinfuse"] == "fused" and len(lines) == 91
    out = tmp_path / "o.jsonl"
    res = runner.invoke(app, ["fuse", *map(str, paths), "-e", str(ext), "-o", str(out),
                              "--matcher", "paper", "--time-offset", "s0=-1000000",
                              "--weights", "0,0.2,0.5,1"])
    assert res.exit_code == 0, res.output
    assert json.loads(out.read_text().splitlines()[0])["matcher"] == "paper"


@pytest.mark.parametrize("args, message", [
    (["--time-offset", "s0"], "SENSOR=USEC"),
    (["--weights", "1,2"], "4 numbers"),
    (["--with-inputs"], "needs an .mcap"),
    (["--matcher", "best"], "unknown matcher"),
])
def test_cli_bad_options_exit_2(session, args, message):
    _, paths, ext = session
    res = CliRunner().invoke(app, ["fuse", *map(str, paths), "-e", str(ext), *args])
    assert res.exit_code == 2
    assert message in res.output and "Traceback" not in res.output


def test_cli_bad_extrinsics_is_one_line(session, tmp_path):
    _, paths, _ = session
    ext = tmp_path / "ext.json"
    ext.write_text('{"kinfuse": "extrinsics", "version": 1, "sensors": {"s0": '
                   '{"sensor_to_world": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}}}')
    res = CliRunner().invoke(app, ["fuse", *map(str, paths), "-e", str(ext)])
    assert res.exit_code == 2 and "not a rigid transform" in res.output


def test_other_formats_and_joint_sets(data_dir, tmp_path):
    """NTU RGB+D (Kinect v2, no timestamps) and offline_processor JSON fuse like any stream."""
    ext = tmp_path / "ext.json"
    ext.write_text(json.dumps({"kinfuse": "extrinsics", "version": 1, "sensors": {
        s: {"sensor_to_world": np.eye(4).tolist()} for s in ("fmt_ntu", "fmt_offline_processor")}}))
    out = tmp_path / "ntu.mcap"
    s = fuse_streams([data_dir / "fmt_ntu.skeleton"], ext, out, isolated="include")
    assert s.frames == 3 and s.people >= 1
    with FusedReader(out) as r:
        frames = list(r)
    assert r.info.joint_set.name == "kinect_v2_25" and frames[1].timestamp_usec == 33_333
    assert frames[0].positions_mm.shape[1:] == (25, 3)
    s = fuse_streams([data_dir / "fmt_offline_processor.json"], ext, tmp_path / "op.jsonl",
                     isolated="include")
    assert s.frames >= 4 and s.person_frames > 0
    from kinfuse.errors import UsageError
    with pytest.raises(UsageError, match="joint set"):
        fuse_streams([data_dir / "fmt_ntu.skeleton", data_dir / "fmt_offline_processor.json"],
                     ext, tmp_path / "x.jsonl")
