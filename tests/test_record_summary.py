"""`kinfuse record`'s table: the fps column is the capture rate in device time, never negative
and the same number while recording as at the end; options the simulated or replayed rig would
ignore are refused; session.json's end time comes after its start."""

from __future__ import annotations

from datetime import datetime

import orjson
import pytest
from typer.testing import CliRunner

from kinfuse.cli.app import app
from kinfuse.cli.record_cmd import _stats_table

runner = CliRunner()


def fps_cells(text: str) -> dict[str, str]:
    """sensor -> its fps cell, from a rendered table."""
    rows = [line.split() for line in text.splitlines() if line.strip().startswith("sensor")]
    # fps, frames, drop, bodies, body fr, s, MB: the fps cell is the 7th from the right (the
    # sync cell before it may be two words: "sub +160us")
    return {r[0]: r[-7] for r in rows if r[0] != "sensor"}


def table_fps(table) -> dict[str, str]:
    """sensor -> its fps cell, from the table's own cells."""
    cols = {c.header: list(c.cells) for c in table.columns}
    return dict(zip(cols["sensor"], cols["fps"], strict=True))


@pytest.mark.parametrize("seconds", ["1", "5"])
def test_fps_without_depth_is_the_body_rate(tmp_path, seconds):
    result = runner.invoke(app, ["record", "--device", "sim", "--scene", "paper", "-s", seconds,
                                 "--no-depth", "-o", str(tmp_path / "s")],
                           env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    cells = fps_cells(result.stdout)
    assert set(cells) == {"sensor0", "sensor1"}
    for v in cells.values():
        assert float(v) == pytest.approx(30.0, abs=0.1)  # 30 body frames a second, device time


def test_the_live_table_and_the_final_one_agree(tmp_path, monkeypatch):
    from kinfuse.record.session import record_session
    from kinfuse.record.sim import SimBackend

    seen = {}
    backend = SimBackend(scene="paper", seconds=2, depth=True, depth_fps=1, ir=False)
    summary = record_session(backend, tmp_path / "s", seconds=2,
                             monitor=lambda stats: seen.update(stats))
    roles = {s: "" for s in summary.sensors}
    live = table_fps(_stats_table(seen, roles, "recording"))
    final = table_fps(_stats_table(summary.sensors, roles, "session", final=True))
    assert live == final
    assert all(float(v) == pytest.approx(30.0, abs=0.1) for v in final.values())


@pytest.mark.parametrize("args", [["--fps", "15"], ["--devices", "0,1"], ["--depth-mode", "WFOV_UNBINNED"],
                                  ["--no-sync"], ["--master", "1"], ["--color", "720P"]])
@pytest.mark.parametrize("device", [["--device", "sim", "--scene", "paper"],
                                    ["--from", "sample_data/sensor0.mkv"]])
def test_options_a_rig_would_ignore_are_refused(tmp_path, args, device):
    out = tmp_path / "s"
    result = runner.invoke(app, ["record", *device, "-s", "1", "--no-depth" if "--scene" in device
                                 else "--no-body-tracking", *args, "-o", str(out)])
    assert result.exit_code == 2, result.output
    assert f"{args[0]} is for live devices (--device k4a)" in result.output
    assert not out.exists()


def test_session_end_time_is_after_its_start(tmp_path, monkeypatch):
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1765497600")
    out = tmp_path / "s"
    result = runner.invoke(app, ["record", "--scene", "paper", "-s", "2", "--no-depth",
                                 "-o", str(out)])
    assert result.exit_code == 0, result.output
    doc = orjson.loads((out / "session.json").read_bytes())
    start, end = (datetime.fromisoformat(doc[k].replace("Z", "+00:00"))
                  for k in ("start_time_utc", "end_time_utc"))
    span = max(s["last_timestamp_usec"] for s in doc["sensors"]) - min(
        s["first_timestamp_usec"] for s in doc["sensors"])
    assert (end - start).total_seconds() == pytest.approx(span / 1e6, abs=0.001)
    assert (end - start).total_seconds() > 1.9
