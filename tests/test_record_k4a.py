"""The live k4a backend over the fake pyk4a: device order, sync roles and delays, start order,
cable errors, recording through both recorders, body tracking through the fake k4abt library."""

import sys

import numpy as np
import orjson
import pytest
from fake_pyk4a import FakeDevice, Rig, build_fake_k4abt, make_pyk4a

from kinfuse.errors import DependencyError, RecordError, UsageError
from kinfuse.io.bodies_jsonl import BodiesJsonlReader
from kinfuse.io.mkv import MkvReader
from kinfuse.record.k4a import DeviceInfo, K4aBackend, plan_sync
from kinfuse.record.k4abt import K4abtSdk
from kinfuse.record.session import record_session


def info(i, sync_in, sync_out):
    return DeviceInfo(i, f"S{i}", sync_in, sync_out)


def roles(plan):
    return [(r.index, r.mode, r.delay_usec) for r in plan]


# -- sync planning -------------------------------------------------------------------------------

def test_master_is_the_device_with_only_sync_out():
    plan = plan_sync([info(0, True, False), info(1, False, True), info(2, True, True)])
    assert roles(plan) == [(1, "MASTER", 0), (0, "SUBORDINATE", 160), (2, "SUBORDINATE", 320)]


def test_delay_steps_are_multiples_of_160():
    plan = plan_sync([info(0, False, True), info(1, True, False)], delay_step_usec=320)
    assert roles(plan) == [(0, "MASTER", 0), (1, "SUBORDINATE", 320)]
    with pytest.raises(UsageError, match="160"):
        plan_sync([info(0, False, True), info(1, True, False)], delay_step_usec=200)


@pytest.mark.parametrize("devices, message", [
    ([info(0, False, False), info(1, False, False)], "no sync cables"),
    ([info(0, False, True), info(1, True, False), info(2, False, False)], r"device 2 \(S2\): no sync cable"),
    ([info(0, True, False), info(1, True, True)], "none can be the master"),
    ([info(0, False, True), info(1, False, True), info(2, True, False)], "both have only SYNC OUT"),
])
def test_cable_problems_say_what_to_plug(devices, message):
    with pytest.raises(RecordError, match=message):
        plan_sync(devices)


def test_single_device_off_and_explicit_master():
    assert roles(plan_sync([info(3, True, False)])) == [(3, "STANDALONE", 0)]
    both = [info(0, False, False), info(1, False, False)]
    assert roles(plan_sync(both, sync="off")) == [(0, "STANDALONE", 0), (1, "STANDALONE", 0)]
    assert roles(plan_sync(both, master=1)) == [(1, "MASTER", 0), (0, "SUBORDINATE", 160)]
    with pytest.raises(UsageError, match="master device 5"):
        plan_sync(both, master=5)


# -- the backend over the fake pyk4a -----------------------------------------------------------

@pytest.fixture(scope="module")
def fake_lib(tmp_path_factory):
    return build_fake_k4abt(tmp_path_factory.mktemp("k4abt"))


@pytest.fixture
def sdk(fake_lib):
    if fake_lib is None:
        pytest.skip("no C compiler to build the fake body tracking library")
    return K4abtSdk(str(fake_lib), str(fake_lib))


@pytest.fixture
def no_sdk(monkeypatch, tmp_path):
    monkeypatch.setenv("KINFUSE_K4ABT_LIB", str(tmp_path / "missing.so"))


def chain_rig(frames=6, **kw):
    """Device 0 subordinate, 1 master, 2 subordinate (daisy chain 1 -> 0 -> 2)."""
    return Rig([FakeDevice("SUB-A", sync_in=True, sync_out=True, frames=frames, **kw),
                FakeDevice("MASTER", sync_out=True, frames=frames, start_usec=2_000_000),
                FakeDevice("SUB-B", sync_in=True, frames=frames, start_usec=3_000_000)])


def backend_for(rig, **kw):
    kw.setdefault("depth_mode", "NFOV_2X2BINNED")
    return K4aBackend(pyk4a_module=make_pyk4a(rig), **kw)


def test_roles_order_and_start_order(no_sdk):
    rig = chain_rig()
    with backend_for(rig) as b:
        assert [s.id for s in b.sensors] == ["MASTER", "SUB-A", "SUB-B"]
        assert [(s.wired_sync_mode, s.subordinate_delay_usec) for s in b.sensors] == [
            ("MASTER", 0), ("SUBORDINATE", 160), ("SUBORDINATE", 320)]
        assert b.sensors[0].calibration_json.startswith(b"{")
        assert b.sensors[0].color_mode == "OFF"  # colour runs for the pulses, kinfuse's writer skips it
        caps = []
        for cap in b.captures(lambda: len(caps) >= 6):
            caps.append(cap)
    starts = [e for e in rig.events if e[0] == "start"]
    assert starts == [("start", "SUB-A", "SUBORDINATE", 160, "OFF"),
                      ("start", "SUB-B", "SUBORDINATE", 320, "OFF"),
                      ("start", "MASTER", "MASTER", 0, "RES_720P")]  # colour drives the pulses
    assert [c.sensor for c in caps[:3]] == ["MASTER", "SUB-A", "SUB-B"]  # master read first
    assert any("colour camera on for master" in n for n in b.notes)
    assert any("no body tracking" in n for n in b.notes)
    stops = [e[1] for e in rig.events if e[0] == "stop"]
    assert stops[0] == "MASTER" and sorted(stops) == ["MASTER", "SUB-A", "SUB-B"]


def test_missing_cable_is_a_clear_error_and_closes_the_probes(no_sdk):
    rig = Rig([FakeDevice("M", sync_out=True), FakeDevice("LOOSE")])
    with pytest.raises(RecordError, match=r"device 1 \(LOOSE\): no sync cable"):
        with backend_for(rig):
            pass
    opened = sum(e[0] == "open" for e in rig.events)
    assert opened == sum(e[0] == "close" for e in rig.events) == 2
    with backend_for(rig, sync="off") as b:  # unsynchronised recording is still possible
        assert [s.wired_sync_mode for s in b.sensors] == ["STANDALONE", "STANDALONE"]


def test_device_selection(no_sdk):
    rig = chain_rig()
    with backend_for(rig, devices=[1, 2]) as b:
        assert [(s.id, s.wired_sync_mode) for s in b.sensors] == [("MASTER", "MASTER"), ("SUB-B", "SUBORDINATE")]
    with pytest.raises(UsageError, match="3 device"):
        with backend_for(rig, devices=[0, 5]):
            pass
    with pytest.raises(RecordError, match="no Azure Kinect connected"):
        with backend_for(Rig([])):
            pass


def test_option_validation():
    with pytest.raises(UsageError, match="15 fps"):
        K4aBackend(depth_mode="WFOV_UNBINNED", fps=30)
    with pytest.raises(UsageError, match="5, 15 or 30"):
        K4aBackend(fps=25)
    with pytest.raises(UsageError, match="depth mode"):
        K4aBackend(depth_mode="NFOV")
    with pytest.raises(UsageError, match="720P"):
        K4aBackend(color_resolution="1080P", color_format="NV12")


def test_without_pyk4a_says_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyk4a", None)
    with pytest.raises(DependencyError, match="pip install pyk4a"):
        with K4aBackend():
            pass


def test_session_with_body_tracking_imu_and_drops(tmp_path, sdk):
    rig = Rig([FakeDevice("M", sync_out=True, frames=20, drop=(3,)),
               FakeDevice("S", sync_in=True, frames=20, start_usec=1_000_000)])
    out = tmp_path / "live"
    summary = record_session(backend_for(rig, k4abt_sdk=sdk), out, seconds=8 / 30)
    assert summary.sensors["M"]["dropped"] == 1 and summary.sensors["S"]["dropped"] == 0
    doc = orjson.loads((out / "session.json").read_bytes())
    assert doc["device_backend"] == "k4a" and doc["recorder"] == "kinfuse" and doc["body_tracking"]
    assert [(s["id"], s["wired_sync_mode"], s["subordinate_delay_usec"]) for s in doc["sensors"]] == [
        ("M", "MASTER", 0), ("S", "SUBORDINATE", 160)]
    for sid, dev, n in (("M", 0, 7), ("S", 1, 8)):  # 8 frame periods; M dropped one
        with MkvReader(out / f"{sid}.mkv") as r:
            depth = list(r.depth_frames())
            assert len(depth) == n and r.serial == sid
            assert r.wired_sync_mode == ("MASTER" if sid == "M" else "SUBORDINATE")
            assert all(d[0, 1] == dev for _, d in depth)
            assert len(r.imu_samples()) == 2 * n
            ts = [t for t, _ in depth]
        with BodiesJsonlReader(out / f"{sid}.bodies.jsonl") as r:
            frames = list(r)
        assert [f.timestamp_usec for f in frames] == ts  # every capture tracked, in order
        k = np.array([d[0, 2] for _, d in depth])
        assert [f.n_bodies for f in frames] == list(k % 4)
        assert frames[1].positions_mm[0, 5, 0] == 5.0  # joint 5 of body 0, the fake's formula


def test_sdk_recorder_when_colour_is_on(tmp_path, no_sdk):
    rig = Rig([FakeDevice("ONE", frames=20)])
    out = tmp_path / "rec"
    summary = record_session(backend_for(rig, color_resolution="720P"), out, seconds=5 / 30)
    assert [e[0] for e in rig.events if e[0].startswith("record")] == ["record_create", "record_close"]
    assert not list(out.glob("*.partial"))
    with MkvReader(out / "ONE.mkv") as r:
        assert len(list(r.depth_frames())) == 5
    assert summary.sensors["ONE"]["frames"] == 5 and summary.sensors["ONE"]["mkv_bytes"] > 0
    assert summary.sensors["ONE"]["bodies"] is None
    doc = orjson.loads((out / "session.json").read_bytes())
    assert doc["recorder"] == "sdk" and doc["sensors"][0]["color_mode"] == "MJPG_720P"
    assert any("no body tracking" in n for n in summary.notes)


def test_unplugged_mid_run_stops_with_the_files_closed(tmp_path, no_sdk):
    rig = Rig([FakeDevice("M", sync_out=True, frames=50, fail_after=4),
               FakeDevice("S", sync_in=True, frames=50)])
    out = tmp_path / "x"
    with pytest.raises(RecordError, match="M: device error .*unplugged"):
        record_session(backend_for(rig), out)
    with MkvReader(out / "M.mkv") as r:
        assert len(list(r.depth_frames())) == 4
    assert sorted(e[1] for e in rig.events if e[0] == "stop") == ["M", "S"]


def test_subordinate_losing_its_cable_times_out_with_a_hint(tmp_path, no_sdk):
    rig = Rig([FakeDevice("M", sync_out=True, frames=50), FakeDevice("S", sync_in=True, frames=3)])
    with pytest.raises(RecordError, match="SYNC IN cable"):
        record_session(backend_for(rig, timeout_ms=10), tmp_path / "x")


def test_disk_full_in_the_sdk_recorder(tmp_path, no_sdk):
    rig = Rig([FakeDevice("ONE", frames=20)], record_fail_after=3)
    with pytest.raises(RecordError, match="disk full"):
        record_session(backend_for(rig, color_resolution="720P"), tmp_path / "x")
    with MkvReader(tmp_path / "x" / "ONE.mkv") as r:  # the recorder closed what it had
        assert len(list(r.depth_frames())) == 3


@pytest.mark.device
def test_real_device_records_one_second(tmp_path):
    pyk4a = pytest.importorskip("pyk4a")
    if pyk4a.connected_device_count() == 0:
        pytest.skip("no Azure Kinect attached")
    summary = record_session(K4aBackend(devices=[0], sync="off"), tmp_path / "real", seconds=1)
    assert all(s["frames"] >= 25 for s in summary.sensors.values())
