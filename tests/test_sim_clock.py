"""--clock-offset: one sensor's device clock shifted, with nothing in the files saying so, while
the truth keeps the true alignment."""

import numpy as np
import orjson
import pytest
from typer.testing import CliRunner

from kinfuse.cli.app import app
from kinfuse.errors import UsageError
from kinfuse.io.bodies_jsonl import BodiesJsonlReader
from kinfuse.io.mkv import MkvReader
from kinfuse.io.truth import TruthReader
from kinfuse.record.sim import SimBackend, simulate

runner = CliRunner()


def _times(sim, sensor):
    return np.array([c.timestamp_usec for c in sim.captures if c.sensor == sensor])


@pytest.mark.parametrize("offset", [250_000, -1_000_000])
def test_the_offset_shifts_exactly_that_sensor_and_nothing_else(offset):
    kw = dict(seed=1, seconds=1.0, depth_fps=2.0, ir=False)
    base = simulate("exercise", **kw)
    shifted = simulate("exercise", clock_offsets={"sensor1": offset}, **kw)
    # Sensor1's device times move by the offset relative to sensor0's (a negative offset
    # starts every clock later by as much, so no device time goes below zero).
    lift = max(0, -offset)
    assert np.array_equal(_times(shifted, "sensor0"), _times(base, "sensor0") + lift)
    assert np.array_equal(_times(shifted, "sensor1"), _times(base, "sensor1") + lift + offset)
    assert min(c.timestamp_usec for c in shifted.captures) > 0
    for a, b in zip(base.captures, shifted.captures, strict=True):
        assert a.bodies.timestamp_usec + (b.timestamp_usec - a.timestamp_usec) \
            == b.bodies.timestamp_usec
        assert np.array_equal(a.bodies.positions_mm, b.bodies.positions_mm)
        assert np.array_equal(a.imu[:, 1:4], b.imu[:, 1:4])
        assert np.allclose(b.imu[:, 0] - a.imu[:, 0], 1000.0 * (b.timestamp_usec
                                                                - a.timestamp_usec))
        if a.depth is not None:
            assert np.array_equal(a.depth, b.depth)
    # The truth stays on the master clock, the joints where they were.
    for ta, tb in zip(base.truth, shifted.truth, strict=True):
        assert tb.timestamp_usec == ta.timestamp_usec + lift
        assert np.array_equal(ta.positions_mm, tb.positions_mm)
    specs = {s.id: s for s in shifted.sensors}
    first = {sid: _times(shifted, sid)[0] for sid in specs}
    assert all(specs[sid].start_offset_usec == first[sid] for sid in specs)


def test_unknown_sensor_is_refused():
    with pytest.raises(UsageError, match="sensor7"):
        SimBackend("exercise", seconds=0.1, depth=False, clock_offsets={"sensor7": 5})


def test_cli_records_the_shifted_clock_without_declaring_it(tmp_path):
    out = tmp_path / "s"
    result = runner.invoke(app, ["--quiet", "record", "--device", "sim", "--scene", "standing",
                                 "--seconds", "0.5", "--depth-fps", "2", "--no-ir", "--out",
                                 str(out), "--clock-offset", "sensor1=1000000"])
    assert result.exit_code == 0, result.output
    times = {}
    for sid in ("sensor0", "sensor1"):
        with BodiesJsonlReader(out / f"{sid}.bodies.jsonl") as r:
            assert r.info.time_offset_usec == 0  # the header does not say so
            times[sid] = [f.timestamp_usec for f in r]
    assert [b - a for a, b in zip(times["sensor0"], times["sensor1"], strict=True)] \
        == [1_000_160] * 15
    with MkvReader(out / "sensor1.mkv") as m0, MkvReader(out / "sensor0.mkv") as m1:
        assert m0.start_offset_usec - m1.start_offset_usec == 1_000_160
    with TruthReader(out / "truth" / "people.jsonl") as tr:
        assert [t.timestamp_usec for t in tr] == times["sensor0"]
    assert b"clock" not in (out / "session.json").read_bytes()
    assert orjson.loads((out / "session.json").read_bytes())["scene"] == "standing"


@pytest.mark.parametrize("value", ["sensor1", "sensor1=soon", "=5"])
def test_cli_rejects_a_malformed_offset(tmp_path, value):
    result = runner.invoke(app, ["record", "--device", "sim", "--seconds", "0.1", "--no-depth",
                                 "--out", str(tmp_path / "s"), "--clock-offset", value])
    assert result.exit_code == 2 and "SENSOR=USEC" in result.output
    assert not (tmp_path / "s").exists()


def test_cli_offset_needs_the_simulator(tmp_path):
    result = runner.invoke(app, ["record", "--device", "k4a", "--out", str(tmp_path / "s"),
                                 "--clock-offset", "sensor1=5"])
    assert result.exit_code == 2 and "--device sim" in result.output
