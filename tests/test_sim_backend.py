"""SimBackend as a record backend: sensors and sync, capture timing, IMU, determinism, the ground
truth files `finish` writes, and the named scenes."""

import numpy as np
import pytest

from kinfuse.camera import CameraCalibration
from kinfuse.errors import UsageError
from kinfuse.io.extrinsics import read_extrinsics
from kinfuse.io.truth import TruthReader
from kinfuse.record.sim import SCENES, SimBackend, simulate
from kinfuse.record.sim.rig import CALIBRATION_PATH, frame_time_usec
from kinfuse.record.sim.scenes import build_scene


def _captures(backend, stop=lambda: False):
    return list(backend.captures(stop))


def test_sensors_have_distinct_serials_wired_sync_and_the_factory_calibration():
    b = SimBackend("crowd", seed=5, seconds=0.1, depth=False)
    specs = b.sensors
    assert [s.id for s in specs] == ["sensor0", "sensor1", "sensor2"]
    assert len({s.serial for s in specs}) == 3 and all(len(s.serial) == 12 for s in specs)
    assert [s.wired_sync_mode for s in specs] == ["MASTER", "SUBORDINATE", "SUBORDINATE"]
    assert [s.subordinate_delay_usec for s in specs] == [0, 160, 320]
    raw = CALIBRATION_PATH.read_bytes()
    assert all(s.calibration_json == raw and s.depth_mode == "NFOV_UNBINNED" for s in specs)
    assert b.session_info() == {"scene": "crowd", "seed": 5, "people": 8, "seconds": 0.1,
                                "depth_fps": 0}


def test_captures_come_in_time_order_with_bodies_every_frame_and_depth_at_its_rate():
    b = SimBackend("paper", seed=0, seconds=1.0, depth_fps=6.0)
    caps = _captures(b)
    assert len(caps) == 2 * 30
    ts = [c.timestamp_usec for c in caps]
    assert ts == sorted(ts)
    for k in range(30):
        m, s = caps[2 * k], caps[2 * k + 1]
        assert (m.sensor, s.sensor) == ("sensor0", "sensor1")
        assert m.timestamp_usec == frame_time_usec(k) and s.timestamp_usec == m.timestamp_usec + 160
        assert m.bodies is not None and m.bodies.timestamp_usec == m.timestamp_usec
        assert m.bodies.frame_id == k
        has_depth = k % 5 == 0
        assert (m.depth is not None) == has_depth and (s.ir is not None) == has_depth
    assert caps[1].bodies.timestamp_usec - caps[0].bodies.timestamp_usec == 160
    assert frame_time_usec(30) - frame_time_usec(0) == 1_000_000


def test_the_accelerometer_reads_gravity_in_its_own_axes():
    b = SimBackend("room4", seed=2, seconds=0.2, depth=False)
    cal = CameraCalibration.from_json(b.sensors[0].calibration_json)
    for cap in _captures(b):
        assert cap.imu.shape == (1, 8) and cap.imu[0, 0] == cap.timestamp_usec * 1000
        acc_depth = cal.accel_to_depth_vector(cap.imu[0, 1:4])
        up_world = b.sensor_to_world[cap.sensor][:3, :3] @ acc_depth
        assert np.allclose(up_world, [0, 0, 9.80665], atol=0.06)
        # The accelerometer's axes are not the depth camera's: the raw reading differs.
        assert not np.allclose(cap.imu[0, 1:4], acc_depth, atol=0.5)


def _same(a, b):
    assert (a.sensor, a.timestamp_usec) == (b.sensor, b.timestamp_usec)
    for x, y in ((a.depth, b.depth), (a.ir, b.ir)):
        assert (x is None) == (y is None)
        if x is not None:
            assert x.tobytes() == y.tobytes()
    assert a.imu.tobytes() == b.imu.tobytes()
    for field in ("ids", "positions_mm", "quat_wxyz", "confidence"):
        assert getattr(a.bodies, field).tobytes() == getattr(b.bodies, field).tobytes()


def test_one_seed_gives_identical_runs_and_files(tmp_path):
    runs = []
    for name in ("a", "b"):
        b = SimBackend("crowd", seed=11, sensors=2, people=4, seconds=0.8, depth_fps=5.0)
        caps = _captures(b)
        b.close()
        b.finish(tmp_path / name)
        runs.append(caps)
    for x, y in zip(*runs, strict=True):
        _same(x, y)
    for f in ("truth/people.jsonl", "truth/extrinsics.json"):
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes()
    other = _captures(SimBackend("crowd", seed=12, sensors=2, people=4, seconds=0.8, depth=False))
    assert any(x.bodies.positions_mm.tobytes() != y.bodies.positions_mm.tobytes()
               for x, y in zip(runs[0], other, strict=True))


def test_body_streams_do_not_depend_on_depth_rendering():
    with_depth = _captures(SimBackend("facing", seed=3, seconds=0.5, depth_fps=10.0))
    without = _captures(SimBackend("facing", seed=3, seconds=0.5, depth=False))
    for a, b in zip(with_depth, without, strict=True):
        assert b.depth is None
        assert a.bodies.positions_mm.tobytes() == b.bodies.positions_mm.tobytes()


def test_finish_writes_the_true_extrinsics_and_people(tmp_path):
    b = SimBackend("paper", seed=4, seconds=1.0, depth=False)
    frames = list(b.frames())
    b2 = SimBackend("paper", seed=4, seconds=1.0, depth=False)
    _captures(b2)
    b2.close()  # the session writer closes the backend before `finish`
    paths = b2.finish(tmp_path)
    assert paths == {"extrinsics": "truth/extrinsics.json", "people": "truth/people.jsonl"}
    ext = read_extrinsics(tmp_path / paths["extrinsics"])
    assert ext.world == {"frame": "floor", "up": "z", "units": "mm"}
    for sid, T in b.sensor_to_world.items():
        assert np.allclose(ext.pose(sid), T, atol=1e-6)
        assert 1500 <= T[2, 3] <= 2000
    with TruthReader(tmp_path / paths["people"]) as reader:
        assert reader.sensors == ["sensor0", "sensor1"]
        assert reader.header["people"] == [1]
        got = list(reader)
    assert len(got) == len(frames) == 30
    for g, (_, t) in zip(got, frames, strict=True):
        assert g.timestamp_usec == t.timestamp_usec
        assert np.allclose(g.positions_mm, t.positions_mm, atol=0.01)
        assert g.sources == t.sources
    assert any(g.sources[0] for g in got)  # the person is seen


def test_stop_ends_the_captures_and_truth_covers_what_was_captured(tmp_path):
    b = SimBackend("paper", seed=0, seconds=2.0, depth=False)
    seen = []
    for cap in b.captures(lambda: len(seen) >= 10):
        seen.append(cap)
    assert len(seen) == 10
    b.finish(tmp_path)
    with TruthReader(tmp_path / "truth" / "people.jsonl") as reader:
        assert len(list(reader)) == 5


def test_scene_defaults():
    rng = np.random.default_rng
    for name in SCENES:
        setup = build_scene(name, rng(0))
        for T in setup.sensor_poses:
            assert 1500 <= T[2, 3] <= 2000
            assert T[2, 2] < -0.1  # the optical axis (z) points down
            assert abs(T[2, 0]) < 0.05  # little roll: image x stays level
    paper = build_scene("paper", rng(0))
    assert len(paper.sensor_poses) == 2 and len(paper.people) == 1
    z0, z1 = (T[:2, 2] / np.linalg.norm(T[:2, 2]) for T in paper.sensor_poses)
    assert 80 <= np.degrees(np.arccos(z0 @ z1)) <= 100
    for box in paper.room.boxes:
        for T in paper.sensor_poses:
            assert 2450 <= np.linalg.norm(np.asarray(box.center_xy) - T[:2, 3]) <= 3050
    crowd = build_scene("crowd", rng(0))
    assert (len(crowd.sensor_poses), len(crowd.people)) == (3, 8)
    assert (crowd.room.width_mm, crowd.room.depth_mm) == (6000, 6000)
    facing = build_scene("facing", rng(0))
    (a, b) = facing.sensor_poses
    assert 4700 <= np.linalg.norm(a[:2, 3] - b[:2, 3]) <= 5300 and len(facing.people) == 3
    assert a[:2, 2] @ b[:2, 2] / np.linalg.norm(a[:2, 2]) / np.linalg.norm(b[:2, 2]) < -0.95
    room4 = build_scene("room4", rng(0))
    assert len(room4.sensor_poses) == 4 and len(room4.people) == 1
    w = room4.room.width_mm
    for T in room4.sensor_poses:  # each in a corner
        x, y = T[:2, 3]
        assert min(x, w - x) < 400 and min(y, w - y) < 400
    walk = build_scene("walk", rng(0))
    assert len(walk.sensor_poses) == 2 and 30 <= walk.seconds <= 40


def test_scene_overrides_and_bad_names():
    setup = build_scene("crowd", np.random.default_rng(0), sensors=4, people=2, seconds=3)
    assert (len(setup.sensor_poses), len(setup.people), setup.seconds) == (4, 2, 3.0)
    with pytest.raises(UsageError, match="unknown scene"):
        SimBackend("disco")
    with pytest.raises(UsageError):
        SimBackend("paper", sensors=0)


def test_simulate_returns_the_session_in_memory():
    sim = simulate("walk", seed=1, seconds=0.5, depth_fps=4.0, ir=False)
    assert sim.sensor_ids == ["sensor0", "sensor1"]
    assert len(sim.truth) == 15 and len(sim.bodies("sensor1")) == 15
    deps = sim.depth_captures("sensor0")
    assert [c.bodies.frame_id for c in deps] == [0, 8] and deps[0].ir is None
    assert sim.info["scene"] == "walk"
    late = simulate("walk", seed=1, seconds=1.0, depth_fps=6.0, depth_from_s=0.5, ir=False)
    assert [c.bodies.frame_id for c in late.depth_captures("sensor1")] == [15, 20, 25]
