"""The session writer with a scripted backend: files, session.json, stops, limits and failures."""

import errno

import numpy as np
import orjson
import pytest

from kinfuse.errors import RecordError, UsageError
from kinfuse.io.bodies_jsonl import BodiesJsonlReader
from kinfuse.io.mkv import MkvReader, scan_structure
from kinfuse.record import session as session_mod
from kinfuse.record.backend import Backend, Capture, SensorSpec
from kinfuse.record.session import SESSION_FILE, record_session
from kinfuse.skeleton import BodyFrame

CALIB = None
SHAPE = (288, 320)  # NFOV_2X2BINNED
PERIOD = 33_333


@pytest.fixture(autouse=True)
def _calibration(data_dir):
    global CALIB
    CALIB = (data_dir / "calibration.json").read_bytes()


def body_frame(ts, k, n):
    ids = np.arange(n) + 1 + 10 * (k // 50)
    pos = np.zeros((n, 32, 3))
    pos[..., 2] = 2000 + k
    quat = np.zeros((n, 32, 4))
    quat[..., 0] = 1
    return BodyFrame(ts, k, ids, pos, quat, np.full((n, 32), 2, np.uint8))


class Scripted(Backend):
    """Two sensors; every capture has bodies, every `depth_every`-th depth (+IR) and IMU
    (none with 0)."""

    name = "scripted"

    def __init__(self, frames=12, depth_every=3, sensors=("a", "b"), tracking=True,
                 fail_after=None, interrupt_after=None, endless=False, with_ir=True):
        self.sensors = [SensorSpec(sid, f"SER{i}", CALIB, depth_mode="NFOV_2X2BINNED",
                                   wired_sync_mode="MASTER" if i == 0 else "SUBORDINATE",
                                   subordinate_delay_usec=160 * i, start_offset_usec=1_000_000,
                                   body_tracking=tracking) for i, sid in enumerate(sensors)]
        self.frames, self.depth_every = frames, depth_every
        self.fail_after, self.interrupt_after, self.endless = fail_after, interrupt_after, endless
        self.with_ir = with_ir
        self.yielded = {s.id: [] for s in self.sensors}
        self.closed = self.finished = False
        self.notes = ["scripted note"]

    def captures(self, stop):
        k = 0
        while self.endless or k < self.frames:
            if stop():
                return
            for i, s in enumerate(self.sensors):
                if self.fail_after is not None and k == self.fail_after:
                    raise RecordError(f"{s.id}: device error: unplugged?")
                if self.interrupt_after is not None and k == self.interrupt_after:
                    raise KeyboardInterrupt
                ts = 1_000_000 + k * PERIOD + 160 * i
                cap = Capture(s.id, ts, bodies=body_frame(ts, k, k % 3), dropped=int(k == 4))
                if self.depth_every and k % self.depth_every == 0:
                    cap.depth = np.full(SHAPE, 1000 + k, np.uint16)
                    cap.depth[0, 0] = i
                    cap.ir = np.full(SHAPE, 7, np.uint16) if self.with_ir else None
                    cap.imu = np.array([[ts * 1000.0, 0, 0, -9.81, ts * 1000.0, 0, 0, 0]])
                self.yielded[s.id].append(cap)
                yield cap
            k += 1

    def close(self):
        self.closed = True

    def session_info(self):
        return {"scene": "unit", "seed": 5}

    def finish(self, session_dir):
        self.finished = True
        (session_dir / "truth").mkdir()
        (session_dir / "truth" / "people.jsonl").write_text("{}\n")
        return {"people": "truth/people.jsonl"}


def read_session(out):
    return orjson.loads((out / SESSION_FILE).read_bytes())


def test_files_and_session_json(tmp_path):
    out = tmp_path / "s"
    backend = Scripted()
    summary = record_session(backend, out)
    assert backend.closed and backend.finished
    assert sorted(p.name for p in out.iterdir()) == [
        "a.bodies.jsonl", "a.mkv", "b.bodies.jsonl", "b.mkv", "session.json", "truth"]
    for i, sid in enumerate("ab"):
        with MkvReader(out / f"{sid}.mkv") as r:
            depth = list(r.depth_frames())
            ir = list(r.ir_frames())
            assert r.serial == f"SER{i}" and r.depth_mode == "NFOV_2X2BINNED"
            assert r.calibration_json == CALIB
            assert r.wired_sync_mode == ("MASTER" if i == 0 else "SUBORDINATE")
            assert r.start_offset_usec == 1_000_000  # the spec's, earlier than b's first capture
            assert len(r.imu_samples()) == 4
        want = [c for c in backend.yielded[sid] if c.depth is not None]
        assert [ts for ts, _ in depth] == [c.timestamp_usec for c in want]
        assert all((d == c.depth).all() for (_, d), c in zip(depth, want, strict=True))
        assert len(ir) == 4 and (ir[0][1] == 7).all()
        with BodiesJsonlReader(out / f"{sid}.bodies.jsonl") as r:
            frames = list(r)
            assert r.info.sensor == sid
        assert [f.timestamp_usec for f in frames] == [c.timestamp_usec for c in backend.yielded[sid]]
        assert [f.n_bodies for f in frames] == [k % 3 for k in range(12)]
        assert summary.sensors[sid]["frames"] == 4 and summary.sensors[sid]["body_frames"] == 12
        assert summary.sensors[sid]["dropped"] == 1 and summary.sensors[sid]["bodies_seen"] == 2
    doc = read_session(out)
    assert doc["kinfuse"] == "session" and doc["status"] == "complete"
    assert doc["device_backend"] == "scripted" and doc["kinfuse_version"]
    assert doc["scene"] == "unit" and doc["seed"] == 5
    assert doc["truth"] == {"people": "truth/people.jsonl"}
    assert doc["notes"] == ["scripted note"] and summary.notes == ["scripted note"]
    a, b = doc["sensors"]
    assert (a["id"], a["serial"], a["wired_sync_mode"], a["subordinate_delay_usec"]) == ("a", "SER0", "MASTER", 0)
    assert (b["wired_sync_mode"], b["subordinate_delay_usec"], b["depth_mode"]) == ("SUBORDINATE", 160, "NFOV_2X2BINNED")
    assert (a["mkv"], a["bodies"], a["frames"]) == ("a.mkv", "a.bodies.jsonl", 4)
    assert doc["start_time_utc"].endswith("Z")
    assert not summary.interrupted and summary.truth == {"people": "truth/people.jsonl"}


def test_stop_flag_keeps_every_frame_and_finalises(tmp_path):
    out = tmp_path / "s"
    backend = Scripted(endless=True)
    calls = {"n": 0}

    def stop():  # like the CLI's SIGINT handler, which only sets a flag
        calls["n"] += 1
        return calls["n"] > 9

    summary = record_session(backend, out, stop=stop)
    assert summary.interrupted
    doc = read_session(out)
    assert doc["status"] == "interrupted"
    assert not list(out.glob("*.partial"))
    for sid in "ab":
        yielded = backend.yielded[sid]
        with MkvReader(out / f"{sid}.mkv") as r:
            assert r.structure.has_cues and r.structure.cut_at is None
            assert len(list(r.depth_frames())) == sum(c.depth is not None for c in yielded)
        with BodiesJsonlReader(out / f"{sid}.bodies.jsonl") as r:
            assert len(list(r)) == len(yielded) > 0


def test_seconds_limit_counts_device_time_and_stops_the_backend(tmp_path):
    out = tmp_path / "s"
    backend = Scripted(frames=300, depth_every=1, sensors=("a",))
    summary = record_session(backend, out, seconds=1.0)
    assert summary.sensors["a"]["frames"] == 30  # 30 fps for one second of device time
    assert len(backend.yielded["a"]) < 40  # the backend was told to stop, not drained
    with MkvReader(out / "a.mkv") as r:
        ts = [t for t, _ in r.depth_frames()]
    assert len(ts) == 30 and ts[-1] - ts[0] < 1_000_000


def test_refuses_an_existing_session_unless_forced(tmp_path):
    out = tmp_path / "s"
    record_session(Scripted(frames=3), out)
    (out / "notes.txt").write_text("mine")
    with pytest.raises(UsageError, match="--force"):
        record_session(Scripted(frames=3), out)
    record_session(Scripted(frames=5, sensors=("c",)), out, force=True)
    names = sorted(p.name for p in out.iterdir())
    assert names == ["c.bodies.jsonl", "c.mkv", "notes.txt", "session.json", "truth"]
    assert (out / "notes.txt").read_text() == "mine"
    (tmp_path / "file").write_text("x")
    with pytest.raises(UsageError, match="not a directory"):
        record_session(Scripted(frames=3), tmp_path / "file", force=True)


class FullDiskWriter:
    """The real writer, until the disk 'fills up' after `ok` captures."""

    def __init__(self, real, ok):
        self.real, self.ok = real, ok

    def write_capture(self, *a):
        if self.real.frames_written >= self.ok:
            raise OSError(errno.ENOSPC, "No space left on device")
        self.real.write_capture(*a)

    def __getattr__(self, name):
        return getattr(self.real, name)


def test_full_disk_ends_with_record_error_and_keeps_what_was_written(tmp_path, monkeypatch):
    real_open = session_mod._open_mkv
    monkeypatch.setattr(session_mod, "_open_mkv", lambda *a: FullDiskWriter(real_open(*a), ok=2))
    out = tmp_path / "s"
    backend = Scripted(frames=30)
    with pytest.raises(RecordError, match="disk full"):
        record_session(backend, out)
    assert backend.closed and not backend.finished
    with MkvReader(out / "a.mkv") as r:
        assert len(list(r.depth_frames())) == 2
    with BodiesJsonlReader(out / "a.bodies.jsonl") as r:
        assert len(list(r)) == 6  # frames 0..5: the capture whose depth hit the full disk is lost
    doc = read_session(out)
    assert doc["status"] == "failed" and "disk full" in doc["error"]
    assert doc["sensors"][0]["frames"] == 2


def test_device_error_mid_run_closes_the_files(tmp_path):
    out = tmp_path / "s"
    backend = Scripted(frames=30, fail_after=5)
    with pytest.raises(RecordError, match="unplugged"):
        record_session(backend, out)
    assert backend.closed
    for sid in "ab":
        with MkvReader(out / f"{sid}.mkv") as r:
            assert len(list(r.depth_frames())) == 2  # frames 0 and 3
    assert read_session(out)["status"] == "failed"


def test_second_ctrl_c_finalises_and_reraises(tmp_path):
    out = tmp_path / "s"
    with pytest.raises(KeyboardInterrupt):
        record_session(Scripted(frames=30, interrupt_after=4), out)
    assert read_session(out)["status"] == "interrupted"
    with MkvReader(out / "b.mkv") as r:
        assert len(list(r.depth_frames())) == 2


def test_no_body_tracking_and_a_sensor_without_depth(tmp_path):
    out = tmp_path / "s"
    backend = Scripted(frames=4, depth_every=0, tracking=False, with_ir=False)  # no depth at all
    summary = record_session(backend, out)
    assert sorted(p.name for p in out.glob("*")) == ["a.mkv", "b.mkv", "session.json", "truth"]
    # the calibration is there even without frames (FFmpeg cannot open a file without clusters,
    # so look at the EBML structure)
    st = scan_structure(out / "a.mkv")
    assert st.clusters == 0 and ("calibration.json", "application/octet-stream", len(CALIB)) in st.attachments
    assert summary.sensors["a"]["bodies"] is None and summary.sensors["a"]["body_tracking"] is False


def test_bad_sensor_ids_are_refused(tmp_path):
    with pytest.raises(RecordError, match="file name"):
        record_session(Scripted(sensors=("../x",)), tmp_path / "s")
    with pytest.raises(RecordError, match="share"):
        record_session(Scripted(sensors=("a", "a")), tmp_path / "t")


def test_monitor_and_progress_see_the_counters(tmp_path):
    seen, progress = [], []
    record_session(Scripted(frames=6), tmp_path / "s", seconds=10, monitor_interval_s=0,
                   monitor=lambda stats: seen.append({k: v.frames for k, v in stats.items()}),
                   progress=lambda done, total=None, note=None: progress.append((done, total, note)))
    assert seen[-1] == {"a": 2, "b": 2}
    assert progress[-1][1] == 10 and progress[-1][2] == "4 frames"
    assert progress[-1][0] == pytest.approx(5 * PERIOD / 1e6, abs=0.01)
