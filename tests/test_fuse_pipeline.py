"""fuse_streams end to end on small synthetic rigs: quality, output format, options, bad input."""

from __future__ import annotations

import json

import numpy as np
import orjson
import pytest
from synthetic import make_rig, write_session

from kinfuse.errors import FormatError, UsageError
from kinfuse.fuse import fuse_streams
from kinfuse.io.bodies_jsonl import BodiesJsonlWriter
from kinfuse.io.extrinsics import read_extrinsics
from kinfuse.io.fused import FusedReader
from kinfuse.score import score_fused
from kinfuse.skeleton import K4ABT32, BodyFrame


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """2 sensors facing the room from opposite corners, 3 people walking circles, 6 s."""
    d = tmp_path_factory.mktemp("synth")
    rig = make_rig(2, 3, seed=3, room_mm=6500.0, fov_deg=110.0)
    paths = write_session(rig, d, 6.0)
    return d, paths, d / "truth" / "extrinsics.json"


def _lines(path):
    with open(path, "rb") as f:
        return [orjson.loads(line) for line in f]


@pytest.mark.parametrize("matcher", ["tracked", "paper"])
def test_people_are_matched_merged_and_kept(session, tmp_path, matcher):
    d, paths, ext = session
    out = tmp_path / "fused.jsonl"
    summary = fuse_streams(paths, ext, out, matcher=matcher)
    assert summary.frames == 180 and summary.people == 3 and not summary.warnings
    figures = score_fused(out, d)
    assert figures["duplicate_rate"] == 0 and figures["wrong_merge_rate"] == 0
    assert figures["missed_rate"] < 0.02  # only the frames before a new person is confirmed
    assert figures["merge_recall"] > 0.98
    assert figures["id_switches"] == 0
    # Flipped bodies (people walking away from a sensor) are relabelled before merging. The
    # mirror images are realistic (the face on the camera's side too), so where a person
    # first comes into view of both sensors, one seeing the back, nothing but the walking
    # direction tells which of the two disagreeing bodies is the mirror image: a newcomer's
    # first frames may come out mirrored (with faces that give the swap away, recall is 1.0).
    assert figures["flipped_sources"] > 50 and figures["flip_recall"] > 0.9
    assert figures["mirrored_rate"] < 0.1
    # Merging two noisy views with the flips repaired beats any single sensor by far.
    assert figures["mpjpe_fused_mm"] < 0.5 * figures["mpjpe_single_mm"]


def test_tracked_is_no_less_accurate_than_paper(session, tmp_path):
    """Issue 10: on the same input the tracked matcher's output is no more often mirrored and
    no less accurate than the paper matcher's."""
    d, paths, ext = session
    figures = {}
    for matcher in ("tracked", "paper"):
        out = tmp_path / f"{matcher}.jsonl"
        fuse_streams(paths, ext, out, matcher=matcher)
        figures[matcher] = score_fused(out, d)
    assert figures["tracked"]["mirrored_rate"] <= figures["paper"]["mirrored_rate"]
    assert figures["tracked"]["mpjpe_fused_mm"] <= figures["paper"]["mpjpe_fused_mm"]


def test_output_format(session, tmp_path):
    _, paths, ext = session
    out = tmp_path / "fused.jsonl"
    fuse_streams(paths, ext, out)
    header, *frames = _lines(out)
    poses = header.pop("sensor_to_world")
    assert header == {"kinfuse": "fused", "version": 1, "joint_set": "k4abt32", "units": "mm",
                      "frame": "world", "sensors": ["s0", "s1"], "matcher": "tracked",
                      "world": read_extrinsics(ext).world}
    assert set(poses) == {"s0", "s1"} and np.array(poses["s0"]).shape == (4, 4)
    assert [f["timestamp_usec"] for f in frames] == sorted(f["timestamp_usec"] for f in frames)
    body = frames[-1]["bodies"][0]
    assert set(body) == {"id", "joint_positions", "joint_orientations", "joint_confidences",
                         "sources", "isolated", "relabelled"}
    assert np.array(body["joint_positions"]).shape == (32, 3)
    q = np.array(body["joint_orientations"])
    assert q.shape == (32, 4) and np.allclose(np.linalg.norm(q, axis=1), 1, atol=1e-4)
    assert set(body["joint_confidences"]) <= {0, 1, 2, 3}
    assert {s["sensor"] for s in body["sources"]} == {"s0", "s1"} and not body["isolated"]
    # The reader gives back what was written.
    with FusedReader(out) as r:
        back = list(r)
    assert r.info.sensors == ["s0", "s1"] and len(back) == len(frames)
    assert np.allclose(back[-1].positions_mm[0], body["joint_positions"])


def test_same_inputs_give_identical_bytes(session, tmp_path):
    _, paths, ext = session
    fuse_streams(paths, ext, tmp_path / "a.jsonl")
    fuse_streams(paths, ext, tmp_path / "b.jsonl")
    assert (tmp_path / "a.jsonl").read_bytes() == (tmp_path / "b.jsonl").read_bytes()


def test_time_offset_option_aligns_streams(session, tmp_path):
    """Without the header offsets the streams are seconds apart; --time-offset fixes it."""
    d, paths, ext = session
    hdr = [json.loads(open(p).readline())["time_offset_usec"] for p in paths]
    stripped = []
    for p in paths:
        lines = open(p).read().splitlines()
        head = json.loads(lines[0])
        del head["time_offset_usec"]
        q = tmp_path / p.name
        q.write_text("\n".join([json.dumps(head)] + lines[1:]) + "\n")
        stripped.append(q)
    bad = fuse_streams(stripped, ext, tmp_path / "bad.jsonl")
    assert bad.multi_source_person_frames == 0  # never two sensors at the same instant
    good = fuse_streams(stripped, ext, tmp_path / "good.jsonl",
                        time_offsets={"s0": hdr[0], "s1": hdr[1]})
    assert good.multi_source_person_frames > 400
    assert (tmp_path / "good.jsonl").read_bytes() == _fused_bytes(paths, ext, tmp_path)


def _fused_bytes(paths, ext, tmp_path):
    fuse_streams(paths, ext, tmp_path / "ref.jsonl")
    return (tmp_path / "ref.jsonl").read_bytes()


def test_rate_and_reference(session, tmp_path):
    _, paths, ext = session
    s = fuse_streams(paths, ext, tmp_path / "r.jsonl", rate_hz=10)
    frames = _lines(tmp_path / "r.jsonl")[1:]
    assert 59 <= s.frames <= 61
    assert np.allclose(np.diff([f["timestamp_usec"] for f in frames]), 100_000, atol=1)
    fuse_streams(paths, ext, tmp_path / "ref.jsonl", reference="s1")
    times = [f["timestamp_usec"] for f in _lines(tmp_path / "ref.jsonl")[1:]]
    assert all((t - 160) % 33_333 == 0 for t in times)  # s1 captures 160 us after s0
    with pytest.raises(UsageError, match="reference sensor 'nope'"):
        fuse_streams(paths, ext, tmp_path / "x.jsonl", reference="nope")


def test_isolated_modes(session, tmp_path):
    _, paths, ext = session
    include = fuse_streams(paths[:1], ext, tmp_path / "i.jsonl", isolated="include")
    confirm = fuse_streams(paths[:1], ext, tmp_path / "c.jsonl", isolated="confirm")
    drop = fuse_streams(paths[:1], ext, tmp_path / "d.jsonl", isolated="drop")
    # One sensor: every body is isolated. Confirming delays each new person by a few frames.
    assert include.person_frames > confirm.person_frames > 0
    assert drop.person_frames == 0
    first = [f for f in _lines(tmp_path / "i.jsonl")[1:] if f["bodies"]][0]["bodies"][0]
    assert first["isolated"] is True and len(first["sources"]) == 1


def test_filters_distance_range_and_area(session, tmp_path):
    _, paths, ext = session
    far = fuse_streams(paths, ext, tmp_path / "f.jsonl", min_distance_mm=100_000)
    assert far.person_frames == 0 and far.sensors["s0"]["dropped"]["near"] > 0
    near = fuse_streams(paths, ext, tmp_path / "n.jsonl", max_range_mm=1000)
    assert near.person_frames == 0 and near.sensors["s1"]["dropped"]["far"] > 0
    # Only the half of the room with x < 0: every fused pelvis stays there.
    half = [[-5000, -5000], [0, -5000], [0, 5000], [-5000, 5000]]
    s = fuse_streams(paths, ext, tmp_path / "a.jsonl", area=half)
    assert s.sensors["s0"]["dropped"]["area"] > 0 and s.person_frames > 0
    pelvis = [b["joint_positions"][0] for f in _lines(tmp_path / "a.jsonl")[1:] for b in f["bodies"]]
    assert max(p[0] for p in pelvis) < 0
    area_file = tmp_path / "area.json"
    area_file.write_text(json.dumps({"kinfuse": "area", "version": 1, "polygon_mm": half}))
    assert fuse_streams(paths, ext, tmp_path / "b.jsonl", area=area_file).person_frames \
        == s.person_frames
    area_file.write_text(json.dumps({"polygon_mm": [[0, 0], [1, 1]]}))
    with pytest.raises(FormatError, match="polygon_mm"):
        fuse_streams(paths, ext, tmp_path / "c.jsonl", area=area_file)


def test_interpolation_between_frames(tmp_path):
    """A sensor 15 ms behind the reference: its bodies are interpolated to the reference's
    instants (linear positions), so a body moving at constant speed lands where it should."""
    ext = tmp_path / "ext.json"
    ext.write_text(json.dumps({"kinfuse": "extrinsics", "version": 1, "sensors": {
        "a": {"sensor_to_world": np.eye(4).tolist()}, "b": {"sensor_to_world": np.eye(4).tolist()}}}))
    rest = np.zeros((32, 3))
    rest[:, 1] = np.linspace(-800, 800, 32)
    rest[:, 0] = np.arange(32) % 5 * 40
    rest[:, 2] = 3000.0
    speed = np.array([1.0, 0, 0]) / 1000  # mm per usec

    def write(path, sensor, delay):
        with BodiesJsonlWriter(path, sensor) as w:
            for k in range(60):
                t = k * 33_333 + delay
                pos = (rest + speed * t)[None]
                w.write(BodyFrame(t, k, np.array([1]), pos, np.tile([1.0, 0, 0, 0], (1, 32, 1)),
                                  np.full((1, 32), 2, np.uint8)))

    write(tmp_path / "a.bodies.jsonl", "a", 0)
    write(tmp_path / "b.bodies.jsonl", "b", 15_000)
    s = fuse_streams([tmp_path / "a.bodies.jsonl", tmp_path / "b.bodies.jsonl"], ext,
                     tmp_path / "o.jsonl")
    assert s.sensors["b"]["interpolated"] > 50
    frames = _lines(tmp_path / "o.jsonl")[1:]
    late = [f for f in frames if f["bodies"] and len(f["bodies"][0]["sources"]) == 2][5]
    truth = rest + speed * late["timestamp_usec"]
    assert np.abs(np.array(late["bodies"][0]["joint_positions"]) - truth).max() < 0.2


def test_sensor_missing_from_extrinsics_is_named(session, tmp_path):
    _, paths, _ = session
    ext = tmp_path / "ext.json"
    ext.write_text(json.dumps({"kinfuse": "extrinsics", "version": 1, "sensors": {
        "s0": {"sensor_to_world": np.eye(4).tolist()}}}))
    with pytest.raises(UsageError, match=r"sensor 's1' is not in the extrinsics"):
        fuse_streams(paths, ext, tmp_path / "o.jsonl")
    assert not (tmp_path / "o.jsonl").exists()


def test_bad_timestamps_early_stop_cut_line_and_nan(session, tmp_path):
    d, paths, ext = session
    lines = open(paths[1], "rb").read().splitlines(keepends=True)
    head, frames = lines[0], lines[1:]
    # Duplicate one frame, swap two, stop 3 s early, cut the last line in half, NaN a joint.
    rec = orjson.loads(frames[20])
    rec["bodies"][0]["joint_positions"][5][0] = None
    frames[20] = orjson.dumps(rec) + b"\n"
    broken = frames[:10] + [frames[10], frames[10]] + [frames[12], frames[11]] + frames[13:90]
    broken.append(frames[90][: len(frames[90]) // 2])
    bad = tmp_path / "s1.bodies.jsonl"
    bad.write_bytes(head + b"".join(broken))
    out = tmp_path / "o.jsonl"
    s = fuse_streams([paths[0], bad], ext, out)
    text = "\n".join(s.warnings)
    assert s.sensors["s1"]["duplicates"] == 1 and s.sensors["s1"]["out_of_order"] == 1
    assert "duplicated timestamp" in text and "went backwards" in text
    assert "stops 3.0 s before the others" in text
    assert "cut last line" in text and "NaN" in text
    assert s.frames == 180 and out.exists()


def test_failure_leaves_no_complete_looking_output(session, tmp_path):
    _, paths, ext = session
    lines = open(paths[1], "rb").read().splitlines(keepends=True)
    bad = tmp_path / "s1.bodies.jsonl"
    bad.write_bytes(b"".join(lines[:50] + [b"{not json\n"] + lines[50:]))
    out = tmp_path / "o.jsonl"
    with pytest.raises(FormatError, match="line 51"):
        fuse_streams([paths[0], bad], ext, out)
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s1.bodies.jsonl"]  # no temporary left


def test_options_are_checked(session, tmp_path):
    _, paths, ext = session
    for kwargs, message in ((dict(matcher="best"), "unknown matcher"),
                            (dict(isolated="maybe"), "--isolated"),
                            (dict(rate_hz=-1), "--rate"),
                            (dict(time_offsets={"zz": 5}), "unknown sensor"),
                            (dict(weights=[1, 2]), "weights")):
        with pytest.raises(UsageError, match=message):
            fuse_streams(paths, ext, tmp_path / "o.jsonl", **kwargs)
    with pytest.raises(UsageError, match="given twice"):
        fuse_streams([paths[0], paths[0]], ext, tmp_path / "o.jsonl")


def test_custom_weights_change_the_merge(session, tmp_path):
    _, paths, ext = session
    fuse_streams(paths, ext, tmp_path / "a.jsonl")
    fuse_streams(paths, ext, tmp_path / "b.jsonl", weights=[0, 0, 1, 1])
    a, b = _lines(tmp_path / "a.jsonl")[-1], _lines(tmp_path / "b.jsonl")[-1]
    pa = np.array([x["joint_positions"] for x in a["bodies"]])
    pb = np.array([x["joint_positions"] for x in b["bodies"]])
    assert pa.shape == pb.shape and not np.allclose(pa, pb)
    assert K4ABT32.n_joints == pa.shape[1]


def test_follow_reads_streams_that_are_still_growing(session, tmp_path):
    """--follow: frames appended while fusing are fused too (the reader stops after 1 s idle)."""
    import threading
    import time

    _, paths, ext = session
    grown = []
    for p in paths:
        lines = open(p, "rb").read().splitlines(keepends=True)
        q = tmp_path / p.name
        q.write_bytes(b"".join(lines[:31]))  # header + 30 frames now, the rest later
        grown.append((q, lines[31:91]))

    def append():
        for k in range(0, 60, 10):
            time.sleep(0.05)
            for q, rest in grown:
                with open(q, "ab") as f:
                    f.write(b"".join(rest[k:k + 10]))

    writer = threading.Thread(target=append)
    writer.start()
    s = fuse_streams([q for q, _ in grown], ext, tmp_path / "o.jsonl", follow=True,
                     follow_timeout_s=1.0)
    writer.join()
    assert s.frames == 90 and s.multi_source_person_frames > 100
