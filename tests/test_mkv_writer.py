"""The MKV writer: read back by kinfuse's reader and by FFmpeg (PyAV), compared in structure to
the real k4arecorder recording in data/."""

import json
from pathlib import Path

import av
import numpy as np
import pytest

from kinfuse.io.mkv import MkvReader, scan_structure
from kinfuse.io.mkv_writer import MkvWriter

DATA = Path(__file__).parent / "data"
REC = DATA / "recording.mkv"
CAL = (DATA / "calibration.json").read_bytes()
START_NS = 2_000_000_000
PERIOD_US = 33_333


def _frames(n, seed=0):
    rng = np.random.default_rng(seed)
    depth = [rng.integers(0, 65535, (576, 640), dtype=np.uint16) for _ in range(n)]
    ir = [rng.integers(0, 4000, (576, 640), dtype=np.uint16) for _ in range(n)]
    ts = [START_NS // 1000 + 1000 + i * PERIOD_US for i in range(n)]
    return ts, depth, ir


def _imu(ts_usec, k=8):
    """k samples after a capture time; float32-exact values so they survive the round trip."""
    t = (ts_usec + np.arange(k) * 800) * 1000.0
    s = np.zeros((k, 8))
    s[:, 0] = t
    s[:, 1:4] = [0.25, -9.75, 0.5]
    s[:, 4] = t + 125
    s[:, 5:8] = [0.0078125, -0.015625, 0.03125]
    return s


def _write(path, n=6, **kw):
    ts, depth, ir = _frames(n)
    opts = dict(serial="000111222333", wired_sync_mode="SUBORDINATE",
                subordinate_delay_ns=160_000, depth_delay_ns=0, start_offset_ns=START_NS)
    opts.update(kw)
    with MkvWriter(path, CAL, **opts) as w:
        for i in range(n):
            w.write_capture(ts[i], depth[i], ir[i])
            w.write_imu(_imu(ts[i]))
    return w, ts, depth, ir


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    path = tmp_path_factory.mktemp("mkv") / "sensor.mkv"
    w, ts, depth, ir = _write(path)
    return path, w, ts, depth, ir


def test_round_trip_with_kinfuse_reader(written):
    path, w, ts, depth, ir = written
    assert w.frames_written == 6 and w.bytes_written == path.stat().st_size
    assert not Path(str(path) + ".partial").exists()
    with MkvReader(path) as r:
        assert r.warnings == []
        assert r.serial == "000111222333"
        assert (r.depth_mode, r.ir_mode, r.color_mode) == ("NFOV_UNBINNED", "ACTIVE", "OFF")
        assert r.wired_sync_mode == "SUBORDINATE"
        assert r.subordinate_delay_ns == 160_000 and r.start_offset_ns == START_NS
        got = list(r.depth_frames())
        assert [t for t, _ in got] == ts
        for (_, a), b in zip(got, depth, strict=True):
            np.testing.assert_array_equal(a, b)
        got_ir = list(r.ir_frames())
        assert [t for t, _ in got_ir] == ts
        np.testing.assert_array_equal(got_ir[3][1], ir[3])
        imu = r.imu_samples()
        np.testing.assert_array_equal(imu, np.concatenate([_imu(t) for t in ts]))
        assert r.calibration_json == CAL
        assert r.calibration.depth.fx == pytest.approx(504.6076, abs=1e-3)
        caps = list(r.captures())
        assert [c[0] for c in caps] == ts
        np.testing.assert_array_equal(caps[2][1], depth[2])
        np.testing.assert_array_equal(caps[2][2], ir[2])
        tracks = {t["name"]: t for t in r.tracks}
        assert tracks["DEPTH"]["frames"] == 6 and tracks["IMU"]["frames"] == 48
        assert tracks["DEPTH"]["fps"] == pytest.approx(30.0, abs=1e-3)


def test_round_trip_with_ffmpeg(written):
    path, _, ts, depth, _ = written
    with av.open(str(path)) as c:
        assert c.metadata["K4A_DEVICE_SERIAL_NUMBER"] == "000111222333"
        assert c.metadata["K4A_START_OFFSET_NS"] == str(START_NS)
        assert c.metadata["title"] == "Azure Kinect"
        streams = {s.metadata.get("title", s.type): s for s in c.streams}
        d = streams["DEPTH"]
        assert d.codec_context.name == "rawvideo"
        assert (d.codec_context.width, d.codec_context.height) == (640, 576)
        assert d.metadata["K4A_DEPTH_MODE"] == "NFOV_UNBINNED"
        assert streams["IMU"].type == "subtitle"
        att = next(s for s in c.streams if s.type == "attachment")
        assert att.metadata["filename"] == "calibration.json"
        assert att.metadata["mimetype"] == "application/octet-stream"
        assert bytes(att.data) == CAL
        frames = [(p.pts * d.time_base * 10**6, bytes(p)) for p in c.demux(d) if p.size]
    assert [int(t) + START_NS // 1000 for t, _ in frames] == ts
    for (_, raw), img in zip(frames, depth, strict=True):
        np.testing.assert_array_equal(np.frombuffer(raw, ">u2").reshape(576, 640), img)


def test_structure_matches_real_recording(tmp_path):
    """Re-mux the real recording (colour, depth, IR, IMU, tags) and compare the layouts."""
    out = tmp_path / "remux.mkv"
    with MkvReader(REC) as r:
        extra = {k: r.tags[k] for k in ("K4A_COLOR_FIRMWARE_VERSION", "K4A_DEPTH_FIRMWARE_VERSION")}
        with MkvWriter(out, r.calibration_json, r.serial, depth_mode=r.depth_mode, fps=5,
                       wired_sync_mode=r.wired_sync_mode, depth_delay_ns=r.depth_delay_ns,
                       start_offset_ns=r.start_offset_ns, color_mode=r.color_mode,
                       extra_tags=extra) as w:
            w.write_imu(r.imu_samples())
            (ts, depth), = r.depth_frames()
            (_, ir), = r.ir_frames()
            (_, jpeg), = r.color_packets()
            w.write_capture(ts, depth, ir, color=jpeg)
    real, ours = scan_structure(REC), scan_structure(out)
    assert ours.timecode_scale_ns == real.timecode_scale_ns == 1000
    assert ours.cut_at is None and ours.has_cues and ours.segment_size is not None

    def layout(st):
        return [(t.number, t.name, t.type, t.codec_id, t.codec_private, t.width, t.height,
                 t.default_duration_ns, t.blocks, t.first_ts) for t in st.tracks.values()]

    assert layout(ours) == layout(real)
    tag_names = {(target, name) for target, _, name, _ in real.tags}
    assert {(target, name) for target, _, name, _ in ours.tags} == tag_names
    values = {name: v for _, _, name, v in real.tags if not name.endswith("_TRACK")}
    assert {name: v for _, _, name, v in ours.tags if not name.endswith("_TRACK")} == values
    assert [a[:2] for a in ours.attachments] == [a[:2] for a in real.attachments]
    # And the reader gives back the same facts as from the original.
    with MkvReader(out) as a, MkvReader(REC) as b:
        (ta, da), = a.depth_frames()
        (tb, db), = b.depth_frames()
        assert ta == tb == 800222
        np.testing.assert_array_equal(da, db)
        np.testing.assert_array_equal(a.imu_samples(), b.imu_samples())
        assert a.duration_usec == b.duration_usec == 463945
        assert {k: v for k, v in a.tags.items() if k.startswith("K4A_") and not k.endswith("_TRACK")} \
            == {k: v for k, v in b.tags.items() if k.startswith("K4A_") and not k.endswith("_TRACK")}


def test_interrupted_writer_leaves_only_partial(tmp_path):
    path = tmp_path / "crash.mkv"
    ts, depth, ir = _frames(3)
    with pytest.raises(RuntimeError, match="device unplugged"):
        with MkvWriter(path, CAL, "000111222333", start_offset_ns=START_NS) as w:
            for i in range(3):
                w.write_capture(ts[i], depth[i], ir[i])
            raise RuntimeError("device unplugged")
    partial = Path(str(path) + ".partial")
    assert not path.exists() and partial.exists()
    # Nothing written before the failure is lost: the .partial reads as a recording.
    with MkvReader(partial) as r:
        assert [t for t, _ in r.depth_frames()] == ts
        assert r.structure.segment_size is None  # never finalised
        assert r.warnings == []


def test_truncated_output_reports_lost_frames(written, tmp_path):
    path = written[0]
    data = path.read_bytes()
    st = scan_structure(path)
    clusters = [off for eid, off in st.top_level if eid == 0x1F43B675]
    cut = tmp_path / "cut.mkv"
    cut.write_bytes(data[: clusters[4] + 100_000])  # inside the 5th capture's cluster
    with MkvReader(cut) as r:
        assert len(list(r.depth_frames())) == 4
        assert r.lost_frames("DEPTH") == 2 and r.lost_frames("IR") == 2
        assert any("2 DEPTH frame(s) lost" in w for w in r.warnings)


def test_same_inputs_give_identical_bytes(tmp_path):
    _write(tmp_path / "a.mkv", n=2)
    _write(tmp_path / "b.mkv", n=2)
    assert (tmp_path / "a.mkv").read_bytes() == (tmp_path / "b.mkv").read_bytes()


def test_other_modes_and_options(tmp_path):
    path = tmp_path / "binned.mkv"
    img = np.full((288, 320), 1234, np.uint16)
    with MkvWriter(path, CAL, "1", depth_mode="NFOV_2X2BINNED", fps=15, ir=False,
                   imu=False) as w:
        w.write_capture(10_000, img)
        w.write_capture(76_667, img)
    with MkvReader(path) as r:
        assert [t["name"] for t in r.tracks] == ["DEPTH"]
        assert r.calibration.depth.width == 320
        assert [t for t, _ in r.depth_frames()] == [10_000, 76_667]
        assert list(r.ir_frames()) == [] and r.imu_samples().shape == (0, 8)
        assert [(t, i) for t, _, i in r.captures()] == [(10_000, None), (76_667, None)]
        assert "K4A_SUBORDINATE_DELAY_NS" not in r.tags
        assert json.loads(r.calibration_json)["CalibrationInformation"]


def test_bad_writes_are_rejected(tmp_path):
    with MkvWriter(tmp_path / "x.mkv", CAL, "1", start_offset_ns=START_NS, imu=False) as w:
        with pytest.raises(ValueError, match="320x288"):
            w.write_capture(START_NS // 1000, np.zeros((288, 320), np.uint16))
        with pytest.raises(ValueError, match="before the start offset"):
            w.write_capture(0, np.zeros((576, 640), np.uint16))
        with pytest.raises(ValueError, match="no IMU track"):
            w.write_imu(np.zeros((1, 8)))
        with pytest.raises(ValueError, match="no COLOR track"):
            w.write_capture(START_NS // 1000, color=b"\xff\xd8")
    with pytest.raises(ValueError, match="closed"):
        w.write_capture(START_NS // 1000, np.zeros((576, 640), np.uint16))
    with pytest.raises(ValueError, match="depth mode"):
        MkvWriter(tmp_path / "y.mkv", CAL, "1", depth_mode="HUGE")
