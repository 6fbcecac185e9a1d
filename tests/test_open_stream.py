"""detect_kind / open_stream / stream_sensors: every body-stream format through one door."""

from __future__ import annotations

import io
import shutil
import sys

import numpy as np
import pytest

from kinfuse.errors import FormatError
from kinfuse.io import detect_kind, open_stream, stream_sensors
from kinfuse.io.bodies_jsonl import BodiesJsonlWriter
from kinfuse.io.extrinsics import Extrinsics, write_extrinsics
from kinfuse.io.mcap import McapCaptureWriter
from kinfuse.skeleton import BodyFrame


def frames(n, J=32):
    rng = np.random.default_rng(9)
    return [BodyFrame(1000 + 33_333 * i, i, np.array([3]), rng.normal(0, 300, (1, J, 3)),
                      np.tile([1.0, 0, 0, 0], (1, J, 1)), np.full((1, J), 2, np.uint8))
            for i in range(n)]


@pytest.fixture
def files(tmp_path, data_dir):
    jsonl = tmp_path / "cam_a.bodies.jsonl"
    with BodiesJsonlWriter(jsonl, "cam_a") as w:
        for f in frames(4):
            w.write(f)
    one = tmp_path / "one.mcap"
    two = tmp_path / "two.mcap"
    for path, sensors in ((one, ["solo"]), (two, ["left", "right"])):
        with McapCaptureWriter(path) as w:
            for s in sensors:
                w.add_sensor(s, None)
                for f in frames(3):
                    w.write_bodies(s, f)
    ext = tmp_path / "extrinsics.json"
    write_extrinsics(ext, Extrinsics({"a": np.eye(4)}))
    return {
        "bodies_jsonl": jsonl,
        "k4abt_json": data_dir / "fmt_offline_processor.json",
        "ntu": data_dir / "fmt_ntu.skeleton",
        "mcap": one,
        "mcap2": two,
        "mkv": data_dir / "recording.mkv",
        "extrinsics": ext,
    }


@pytest.mark.parametrize("kind", ["bodies_jsonl", "k4abt_json", "ntu", "mcap", "mkv",
                                  "extrinsics"])
def test_detect_kind(files, kind):
    assert detect_kind(files[kind]) == kind


def test_detect_kind_by_content_when_the_suffix_says_nothing(files, tmp_path):
    for kind in ("bodies_jsonl", "k4abt_json", "mcap", "mkv"):
        plain = tmp_path / f"{kind}.dat"
        shutil.copy(files[kind], plain)
        assert detect_kind(plain) == kind
    assert detect_kind("-") == "bodies_jsonl"


@pytest.mark.parametrize(
    "kind, sensor, n_frames, fmt",
    [("bodies_jsonl", "cam_a", 4, "bodies_jsonl"), ("k4abt_json", "fmt_offline_processor", 4,
                                                     "k4abt_json"),
     ("ntu", "fmt_ntu", 3, "ntu"), ("mcap", "solo", 3, "mcap")],
)
def test_open_stream_reads_every_format(files, kind, sensor, n_frames, fmt):
    with open_stream(files[kind]) as s:
        got = list(s)
        assert s.info.sensor == sensor and s.info.format == fmt
    assert len(got) == n_frames
    assert all(isinstance(f, BodyFrame) for f in got)
    assert stream_sensors(files[kind]) == [sensor]


def test_sensor_names_a_stream_or_picks_one(files):
    with open_stream(files["ntu"], sensor="kinect2") as s:
        assert s.info.sensor == "kinect2"
    with open_stream(files["k4abt_json"], sensor="east") as s:
        assert s.info.sensor == "east"
    assert stream_sensors(files["mcap2"]) == ["left", "right"]
    with open_stream(files["mcap2"], sensor="right") as s:
        assert s.info.sensor == "right" and len(list(s)) == 3
    with pytest.raises(FormatError, match="left, right"):
        open_stream(files["mcap2"])


def test_stdin_is_a_body_stream(files, monkeypatch):
    data = files["bodies_jsonl"].read_bytes()
    monkeypatch.setattr(sys, "stdin", type("Stdin", (), {"buffer": io.BytesIO(data)})())
    with open_stream("-") as s:
        assert len(list(s)) == 4 and s.info.sensor == "cam_a"


def test_what_is_not_a_body_stream(files, tmp_path):
    with pytest.raises(FormatError, match="is a mkv file, not a body stream"):
        open_stream(files["mkv"])
    with pytest.raises(FormatError, match="not a body stream"):
        open_stream(files["extrinsics"])
    with pytest.raises(FormatError, match="file not found"):
        open_stream(tmp_path / "missing.bodies.jsonl")
    with pytest.raises(FormatError, match="directory"):
        detect_kind(tmp_path)
    junk = tmp_path / "junk.json"
    junk.write_bytes(b'{"hello": "world"}\n')
    with pytest.raises(FormatError, match="line 1"):
        open_stream(junk)
    odd = tmp_path / "notes.txt"
    odd.write_bytes(b"just some text\n")
    with pytest.raises(FormatError, match="unknown file type"):
        detect_kind(odd)
