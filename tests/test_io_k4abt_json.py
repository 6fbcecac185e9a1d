"""offline_processor JSON: the sample's real layout, chunk boundaries, truncation, bad input."""

from __future__ import annotations

import json

import numpy as np
import orjson
import pytest

import kinfuse.io.k4abt_json as k4abt_json
from kinfuse.errors import FormatError
from kinfuse.io.k4abt_json import K4abtJsonReader
from kinfuse.skeleton import K4ABT32, Confidence

FIXTURE = "fmt_offline_processor.json"


def read_all(path, **kw):
    with K4abtJsonReader(path, **kw) as r:
        return r, list(r)


@pytest.fixture
def doc(data_dir):
    return json.loads((data_dir / FIXTURE).read_text())


def write(tmp_path, doc, name="cam.json", **dump):
    path = tmp_path / name
    path.write_text(json.dumps(doc, **dump))
    return path


def test_reads_the_sample_layout(data_dir, doc):
    reader, frames = read_all(data_dir / FIXTURE)
    assert reader.info.sensor == "fmt_offline_processor"
    assert reader.info.format == "k4abt_json"
    assert reader.info.joint_set is K4ABT32
    assert reader.info.extra["k4abt_sdk_version"] == "1.1.2"
    assert reader.info.extra["source_file"] == "C:\\captures\\[room A] cam_1.mkv"
    assert reader.info.extra["n_frames"] == 4
    assert [f.frame_id for f in frames] == [0, 1, 3, 4]
    assert [f.timestamp_usec for f in frames] == [t["timestamp_usec"] for t in doc["frames"]]
    assert [f.n_bodies for f in frames] == [1, 2, 0, 1]
    np.testing.assert_array_equal(frames[1].ids, [1, 2])
    want = doc["frames"][1]["bodies"][1]
    np.testing.assert_array_equal(frames[1].positions_mm[1], want["joint_positions"])
    np.testing.assert_array_equal(frames[1].quat_wxyz[1], want["joint_orientations"])
    assert (frames[0].confidence == Confidence.MEDIUM).all()  # the sample has no confidences
    assert reader.warnings == []


def test_sensor_name_can_be_given(data_dir):
    reader, _ = read_all(data_dir / FIXTURE, sensor="north")
    assert reader.info.sensor == "north"


@pytest.mark.parametrize("chunk", [5, 97, 4096])
def test_chunk_boundaries_do_not_matter(data_dir, monkeypatch, chunk):
    _, want = read_all(data_dir / FIXTURE)
    monkeypatch.setattr(k4abt_json, "CHUNK_BYTES", chunk)
    reader, got = read_all(data_dir / FIXTURE)
    assert reader.info.extra["source_file"] == "C:\\captures\\[room A] cam_1.mkv"
    assert len(got) == len(want)
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(a.positions_mm, b.positions_mm)
        assert a.timestamp_usec == b.timestamp_usec


@pytest.mark.parametrize("chunk", [3, 1 << 20])
def test_strings_with_escapes_and_brackets(tmp_path, doc, monkeypatch, chunk):
    monkeypatch.setattr(k4abt_json, "CHUNK_BYTES", chunk)
    tricky = 'a "quoted" \\ back\\\\slash {not [an] object}, "x": 1 \\"'
    doc["source_file"] = tricky
    doc["zz_note"] = {"nested": [[{"deep": tricky}]]}
    reader, frames = read_all(write(tmp_path, doc))
    assert reader.info.extra["source_file"] == tricky
    assert reader.header["zz_note"]["nested"][0][0]["deep"] == tricky
    assert len(frames) == 4


def test_compact_layout_in_any_key_order(tmp_path, doc):
    ordered = {k: doc[k] for k in ("k4abt_sdk_version", "source_file", "joint_names", "bone_list",
                                   "frames")}
    reader, frames = read_all(write(tmp_path, ordered, separators=(",", ":")))
    assert [f.frame_id for f in frames] == [0, 1, 3, 4]


def test_old_spine_naval_spelling_and_lower_case_names_are_accepted(tmp_path, doc):
    doc["joint_names"] = [n.lower() for n in doc["joint_names"]]
    doc["joint_names"][1] = "SPINE_NAVAL"
    _, frames = read_all(write(tmp_path, doc))
    assert len(frames) == 4


def test_truncated_file_yields_complete_frames_and_warns(data_dir, tmp_path):
    data = (data_dir / FIXTURE).read_bytes()
    cut = data.index(b'"frame_id": 3') + 40  # inside frame 3, the body-less one
    path = tmp_path / "cut.json"
    path.write_bytes(data[:cut])
    reader, frames = read_all(path)
    assert [f.frame_id for f in frames] == [0, 1]
    assert any("joint_names missing" in w for w in reader.warnings)
    assert any(f"byte {cut}" in w and "read 2 complete frames" in w for w in reader.warnings)


def test_bad_json_in_a_frame_names_the_byte(data_dir, tmp_path):
    data = (data_dir / FIXTURE).read_bytes()
    at = data.index(b'"frame_id": 4') + len(b'"frame_id": ')
    path = tmp_path / "bad.json"
    path.write_bytes(data[:at] + b"4x" + data[at + 1:])
    with pytest.raises(FormatError, match="byte ") as e:
        read_all(path)
    where = int(e.value.where.split()[1])
    assert abs(where - at) <= 2, (where, at)
    assert "not valid JSON" in e.value.expected


def test_wrong_joint_count_is_rejected(tmp_path, doc):
    doc["frames"][1]["bodies"][0]["joint_positions"].pop()
    with pytest.raises(FormatError, match="32x"):
        read_all(write(tmp_path, doc))


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda d: d["joint_names"].reverse(), "unknown joint set"),
        (lambda d: d["joint_names"].pop(), "unknown joint set: 31 joints"),
        (lambda d: d.update(k4abt_sdk_version="0.9.5"), "unsupported version '0.9.5'"),
        (lambda d: d.pop("k4abt_sdk_version"), "k4abt_sdk_version: missing"),
        (lambda d: d.pop("joint_names"), "joint_names: missing"),
        (lambda d: d.update(frames={"a": 1}), "frames must be an array"),
        (lambda d: d.update(frames=None), "frames must be an array"),
        (lambda d: d["frames"].insert(1, 5), "elements must be objects"),
        (lambda d: d["frames"][0].update(num_bodies=3), "num_bodies is 3"),
        (lambda d: d["frames"][0].pop("timestamp_usec"), "timestamp_usec"),
    ],
)
def test_bad_header_and_frames_are_rejected(tmp_path, doc, change, message):
    change(doc)
    with pytest.raises(FormatError) as e:
        read_all(write(tmp_path, doc, indent=4))
    assert message in str(e.value)


@pytest.mark.parametrize(
    "data, message",
    [
        (b"", "empty file"),
        (b"   [1, 2]", "byte 3: expected a JSON object"),
        (b'{"frames": []} x', "byte 15: unexpected data after the JSON object"),
        (b'{"frames": []]}', "byte 13: mismatched"),
        (b'{"frames": []}}', "byte 14: unexpected data"),
        (b'{"frames": []}]', "byte 14: unexpected data"),
        (b'{"frames": [}]}', "mismatched"),
        (b'{"a" 1}', "expected \"name\": value"),
    ],
)
def test_not_offline_processor_json(tmp_path, data, message):
    path = tmp_path / "x.json"
    path.write_bytes(data)
    with pytest.raises(FormatError) as e:
        read_all(path)
    assert message in str(e.value)


def test_many_frames_stream_with_small_chunks(tmp_path, doc, monkeypatch):
    """Frames are handed out one at a time: the scanner keeps one frame and one chunk."""
    doc["frames"] = [dict(doc["frames"][1], frame_id=i, timestamp_usec=i * 33_333)
                     for i in range(300)]
    path = write(tmp_path, doc)
    monkeypatch.setattr(k4abt_json, "CHUNK_BYTES", 8192)
    seen = []
    with K4abtJsonReader(path) as r:
        for f in r:
            seen.append(f.frame_id)
    assert seen == list(range(300))
    assert len(orjson.dumps(doc)) > 100 * 8192  # the file is far bigger than what is kept


def test_null_joints_are_dropped_and_counted(tmp_path, doc):
    # nlohmann::json writes a NaN float as null
    doc["frames"][1]["bodies"][1]["joint_positions"][7] = [None, None, None]
    doc["frames"][3]["bodies"][0]["joint_orientations"][2][0] = None
    reader, frames = read_all(write(tmp_path, doc))
    assert reader.dropped_joints == 2
    assert any("dropped 2 NaN" in w for w in reader.warnings)
    assert frames[1].confidence[1, 7] == Confidence.NONE
    np.testing.assert_array_equal(frames[1].positions_mm[1, 7], 0.0)
    assert frames[3].confidence[0, 2] == Confidence.NONE
    assert frames[1].confidence[1, 6] == Confidence.MEDIUM
