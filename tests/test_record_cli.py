"""`kinfuse record` end to end: options, the summary table, exit codes, and a real SIGTERM."""

import os
import signal
import subprocess
import sys
import time

import orjson
import pytest
from typer.testing import CliRunner

from kinfuse.cli.app import app
from kinfuse.cli.record_cmd import _parse_devices, _Signals
from kinfuse.errors import UsageError

runner = CliRunner()


def session(path):
    return orjson.loads((path / "session.json").read_bytes())


def test_playback_prints_the_summary_and_refuses_to_overwrite(tmp_path, data_dir, monkeypatch):
    monkeypatch.setenv("KINFUSE_K4ABT_LIB", str(tmp_path / "missing.so"))
    out = tmp_path / "s"
    rec = str(data_dir / "recording.mkv")
    result = runner.invoke(app, ["record", "--out", str(out), "--from", rec])
    assert result.exit_code == 0, result.output
    assert "recording" in result.stdout and "standalone" in result.stdout  # named by its file
    assert "no body tracking" in result.output
    assert session(out)["device_backend"] == "playback"
    again = runner.invoke(app, ["record", "--out", str(out), rec])  # positional recordings too
    assert again.exit_code == 2 and "--force" in again.output
    forced = runner.invoke(app, ["record", "--out", str(out), "--force", "--device", "playback", rec])
    assert forced.exit_code == 0, forced.output


@pytest.mark.parametrize("args, message", [
    (["--device", "nope"], "one of k4a, playback, sim"),
    (["--device", "sim", "x.mkv"], "need --device playback"),
    (["--device", "playback"], "needs recordings"),
    (["--device", "k4a", "--fps", "25"], "5, 15 or 30"),
])
def test_bad_options_exit_2(tmp_path, args, message):
    result = runner.invoke(app, ["record", "--out", str(tmp_path / "s"), *args])
    assert result.exit_code == 2
    assert message in result.output


def test_device_list_parsing():
    assert _parse_devices("0, 2") == [0, 2] and _parse_devices(None) is None
    with pytest.raises(UsageError, match="indices"):
        _parse_devices("0,x")


def test_signal_handler_sets_the_flag_then_aborts():
    from kinfuse.cli import signals

    signals.state.signum, signals.state.count, signals.state.raised = None, 0, False
    try:
        with _Signals() as s:
            assert not s.event.is_set()
            signals._handle(signal.SIGTERM, None)
            assert s.event.is_set()
            with pytest.raises(KeyboardInterrupt):
                signals._handle(signal.SIGINT, None)
            signals._handle(signal.SIGINT, None)  # a third: the unwinding is not cut short
    finally:
        signals.state.signum, signals.state.count, signals.state.raised = None, 0, False


def _sim_available():
    try:
        from kinfuse.record.sim import SimBackend  # noqa: F401
    except ImportError:
        return False
    return True


needs_sim = pytest.mark.skipif(not _sim_available(), reason="simulator backend not available")


@needs_sim
def test_sim_session_with_truth(tmp_path):
    out = tmp_path / "sim"
    result = runner.invoke(app, ["record", "--out", str(out), "--scene", "paper", "--seconds", "1",
                                 "--no-depth"])
    assert result.exit_code == 0, result.output
    doc = session(out)
    assert doc["device_backend"] == "sim" and doc["status"] == "complete"
    assert all((out / p).exists() for p in doc["truth"].values())
    assert [s["body_frames"] for s in doc["sensors"]] == [30, 30]
    assert "ground truth" in result.output


@needs_sim
def test_sigterm_stops_cleanly(tmp_path):
    out = tmp_path / "long"
    env = {**os.environ, "COLUMNS": "100"}
    proc = subprocess.Popen([sys.executable, "-m", "kinfuse", "record", "--out", str(out), "--device",
                             "sim", "--scene", "paper", "--seconds", "600", "--no-depth"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    try:
        deadline = time.monotonic() + 60
        while not any(out.glob("*.bodies.jsonl.partial")) or \
                (out / "sensor0.bodies.jsonl.partial").stat().st_size < 20_000:
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "the recording never got going"
            time.sleep(0.1)
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr.decode()
    assert b"SIGTERM: stopping" in stderr
    doc = session(out)
    assert doc["status"] == "interrupted"
    assert not list(out.glob("*.partial"))
    for s in doc["sensors"]:
        lines = (out / s["bodies"]).read_bytes().splitlines()
        assert len(lines) == s["body_frames"] + 1 > 10  # header + every frame, none cut
        assert all(line.endswith(b"}") for line in lines)


def test_realism_switches_the_simulated_error_models(tmp_path):
    def record(name, *extra):
        out = tmp_path / name
        result = runner.invoke(app, ["record", "--device", "sim", "--scene", "facing", "--seed", "2",
                                     "-s", "4", "--no-depth", "--out", str(out), *extra])
        assert result.exit_code == 0, result.output
        return (out / "sensor0.bodies.jsonl").read_bytes()

    basic = record("basic")
    assert record("default") == basic  # the facing scene's own models are the basic ones
    assert record("realistic", "--realism", "realistic") != basic
    bad = runner.invoke(app, ["record", "--device", "sim", "--realism", "wild", "--out",
                              str(tmp_path / "x")])
    assert bad.exit_code == 2 and "--realism" in bad.output
    assert not (tmp_path / "x").exists()
