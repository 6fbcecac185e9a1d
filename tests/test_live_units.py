"""The live layer's parts without a network: names, endpoints, payloads, the time mapping."""

from __future__ import annotations

import numpy as np
import orjson
import pytest

from kinfuse.errors import FormatError, UsageError
from kinfuse.fuse.live import LatencyHistogram
from kinfuse.fuse.live_clock import InstantGrid, OffsetEstimator, frame_period_usec
from kinfuse.io.bodies_jsonl import frame_line, header_record
from kinfuse.skeleton import K4ABT32, BodyFrame
from kinfuse.transport import keys, wire
from kinfuse.transport.session import check_endpoint


@pytest.mark.parametrize("name", ["", "a/b", "x*", "$y", "q?", "h#", "@admin", " pad"])
def test_names_that_are_no_key_chunk_are_refused(name):
    with pytest.raises(UsageError, match="name"):
        keys.check_name(name, "rig")


def test_keys_of_a_rig():
    assert keys.bodies_key("lab", "s0") == "kinfuse/lab/s0/bodies"
    assert keys.sensor_of(keys.token_key("lab", "s0", "abc")) == "s0"
    assert keys.publisher_of(keys.token_key("lab", "s0", "abc")) == "abc"
    with pytest.raises(UsageError, match="reserved"):
        keys.check_name("fused", "sensor")


@pytest.mark.parametrize("bad", ["foo", "tcp/127.0.0.1", "tcp/127.0.0.1:70000", "carrier/x:1"])
def test_bad_endpoints(bad):
    with pytest.raises(UsageError):
        check_endpoint(bad, "--listen")


def test_good_endpoints():
    for e in ("tcp/127.0.0.1:7447", "udp/[::1]:7447", "tcp/host.example:1?iface=eth0"):
        assert check_endpoint(e, "--connect") == e


def test_a_frame_goes_out_as_its_jsonl_line_and_back():
    rng = np.random.default_rng(0)
    f = BodyFrame(1_000, 3, np.array([7]), np.round(rng.normal(size=(1, 32, 3)) * 1000, 2),
                  np.tile([1.0, 0, 0, 0], (1, 32, 1)), np.full((1, 32), 2, np.uint8))
    payload = wire.frame_payload(f)
    assert payload == frame_line(f) and not payload.endswith(b"\n")
    _, info = wire.parse_header("kinfuse/r/s/header", orjson.dumps(header_record("s")))
    back = wire.FrameDecoder(info, "kinfuse/r/s/bodies").decode(payload)
    assert back.timestamp_usec == 1_000 and back.ids.tolist() == [7]
    np.testing.assert_array_equal(back.positions_mm, f.positions_mm)
    with pytest.raises(FormatError, match="kinfuse/r/s/bodies:message 2"):
        d = wire.FrameDecoder(info, "kinfuse/r/s/bodies")
        d.decode(payload)
        d.decode(b'{"timestamp_usec": 1, "bodies": [{"body_id": 1}]}')


def test_a_header_message_carries_host_and_start():
    doc = orjson.loads(wire.header_payload(header_record("s", K4ABT32), "pc1", "z1",
                                           "2026-01-01T00:00:00.000Z"))
    assert doc["host"] == "pc1" and doc["publisher"] == "z1" and doc["kinfuse"] == "bodies"
    with pytest.raises(FormatError, match="kinfuse/r/s/header"):
        wire.parse_header("kinfuse/r/s/header", b'{"kinfuse": "fused"}')


def test_the_offset_is_the_lower_envelope_of_arrival_minus_device_time():
    """Delays are never negative and only sometimes large: the estimate is the clock offset
    plus the smallest delay, whatever the spikes."""
    rng = np.random.default_rng(1)
    est = OffsetEstimator()
    offset = 5_000_000_000
    for i in range(300):
        d = i * 33_333
        delay = 1_000 + rng.exponential(3_000) + (80_000 if i % 37 == 0 else 0)
        est.add(d, int(d + offset + delay))
    assert offset + 1_000 <= est.value <= offset + 1_200
    assert est.jumped(300 * 33_333, 300 * 33_333 + offset - 2_000_000)  # a new clock


def test_a_replay_at_twice_real_time_maps_on_the_fusers_pace():
    est = OffsetEstimator(speed=2.0)
    for i in range(20):
        est.add(i * 33_333, 10**9 + i * 16_667 + 500)
    assert abs(est.device_to_rig(40 * 33_333) - (10**9 + 40 * 16_667 + 500)) < 50
    assert frame_period_usec([i * 33_333 for i in range(8)], 2.0) == pytest.approx(16_666.5)


def test_instants_snap_to_the_nearest_and_step_in_device_time():
    g = InstantGrid(1_000_000, 16_666.5, 33_333)
    assert g.nearest(1_000_000 + 16_666.5 * 3 + 8_000) == 3
    assert g.nearest(1_000_000 + 16_666.5 * 3 + 8_400) == 4
    assert g.time(2) == 1_066_666


def test_latency_percentiles():
    h = LatencyHistogram()
    for v in range(1, 101):
        h.add(v * 1000)
    assert h.percentile_ms(50) == pytest.approx(50, abs=1)
    assert h.percentile_ms(99) == pytest.approx(99, abs=1)


def test_the_anchors_frames_keep_their_instants_when_its_offset_improves():
    """Its first frames came 20 ms late (a busy start); a faster one lowers its offset by
    20 ms, more than half a 30 ms period at 2x: it still lands on its own instant."""
    est = OffsetEstimator(speed=2.0)
    for i in range(8):
        est.add(i * 33_333, 10**9 + i * 16_667 + 20_000)
    g = InstantGrid(est.device_to_rig(7 * 33_333), 16_666.5, 33_333)
    g.follow(est.value)
    est.add(8 * 33_333, 10**9 + 8 * 16_667)  # on time
    g.follow(est.value)
    assert g.nearest(est.device_to_rig(8 * 33_333)) == 1
    assert abs(g.time(1) - g.time(0) - 33_333) <= 1  # timestamps keep their grid


def _walker(t_usec: np.ndarray, lag_usec: float, body_id: int) -> list[BodyFrame]:
    """One person walking an irregular path (no period to alias), seen at times t, as a sensor
    whose frames are `lag_usec` late would report them (the position of t - lag at t)."""
    J = K4ABT32.n_joints
    frames = []
    base = np.linspace(-200.0, 200.0, J)[:, None] * np.array([0.0, 1.0, 0.2])
    for k, t in enumerate(t_usec.tolist()):
        s = (t - lag_usec) / 1e6
        centre = np.array([900 * np.sin(0.9 * s) + 300 * np.sin(2.3 * s + 1),
                           150 * np.sin(3.1 * s), 3000 + 600 * np.cos(0.7 * s)])
        pos = (centre + base)[None]
        frames.append(BodyFrame(int(t), k, np.array([body_id]), pos,
                                np.tile([1.0, 0.0, 0.0, 0.0], (1, J, 1)),
                                np.full((1, J), 2, np.uint8)))
    return frames


def test_motion_refiner_finds_a_sensor_a_100_ms_late_off_the_thread():
    from kinfuse.fuse.live_motion import MotionRefiner

    t = np.arange(0, 12_000_000, 33_333)
    m = MotionRefiner(K4ABT32, [np.eye(4), np.eye(4)], first_usec=0)
    for i, lag in ((0, 0.0), (1, 100_000.0)):
        for f in _walker(t, lag, body_id=i + 1):
            m.add(i, int(f.timestamp_usec), int(f.timestamp_usec), f)
    assert m.due(0)
    m.start(0, {0: ("a", 1.0, 0.0), 1: ("b", 1.0, 0.0)}, 0, 33_333.0)
    m._job.join(60)
    est = m.poll()
    assert est is not None and m.poll() is None  # taken once
    assert abs(est[1].error_usec + 100_000) <= 4_000, est[1]
    assert est[0].error_usec == 0  # the reference
    assert not m.due(1_000_000)  # the next one waits EVERY_USEC


def test_a_motion_estimate_is_applied_when_two_agree_and_it_moves_a_frame():
    """Where the device clocks say nothing (None: PCs' clocks unrelated), motion moves a
    sensor only on two confident estimates in a row, more than 1.5 frames from its arrivals."""
    from kinfuse.fuse.live_motion import ARRIVALS, Mapping, decide
    from kinfuse.fuse.offsets import OffsetEstimate

    def est(err, contrast=80.0, pairs=1):
        return OffsetEstimate("b", 0, err, pairs, contrast)

    frame = 33_333.0

    def applied(e, prev, current=ARRIVALS):
        return decide(e, prev, current, None, frame).mode == "motion"

    assert decide(est(-98_000), est(-101_000), ARRIVALS, None, frame) == Mapping("motion",
                                                                                 -98_000.0)
    assert not applied(est(-98_000), None)  # one alone is not enough
    assert not applied(est(-98_000), est(-20_000))  # the two disagree
    assert not applied(est(-15_000), est(-14_000))  # within a frame: arrivals win
    assert not applied(est(-45_000), est(-44_000))  # nor within 1.5 frames
    kept = Mapping("motion", -100_000.0)
    assert decide(est(-98_000), est(-99_000), kept, None, frame) == kept  # already applied
    assert not applied(est(-98_000, contrast=5.0), est(-99_000))  # flat cost
    assert not applied(est(None), est(-99_000))
