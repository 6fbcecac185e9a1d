"""Progress of the long commands: done / total and the time left, the total known up front
(the inputs' sizes, the recording's length)."""

from __future__ import annotations

import io
import re
from pathlib import Path

from rich.console import Console
from typer.testing import CliRunner

from kinfuse.cli import console
from kinfuse.cli.app import app
from kinfuse.cli.record_cmd import time_left

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sample_data"
STREAMS = sorted(SAMPLE.glob("*.bodies.jsonl"))
TRUTH = SAMPLE / "truth" / "extrinsics.json"


def test_fuse_reports_bytes_read_of_all_inputs(tmp_path):
    from kinfuse.fuse import fuse_streams

    calls = []
    fuse_streams([str(s) for s in STREAMS], TRUTH, str(tmp_path / "f.jsonl"),
                 progress=lambda done, total, note: calls.append((done, total, note)))
    size = sum(s.stat().st_size for s in STREAMS)
    assert calls and all(total == size for _, total, _ in calls)
    done = [d for d, _, _ in calls]
    assert done == sorted(done) and 0 < done[-1] <= size
    assert re.fullmatch(r"\d+ frames, \d+ (person|people)", calls[-1][2])


def test_fuse_reports_frames_for_stdin(tmp_path):
    """No size to go by: frames, total unknown."""
    from kinfuse.fuse import fuse_streams

    calls = []
    import sys

    old = sys.stdin
    sys.stdin = io.TextIOWrapper(io.BytesIO(STREAMS[0].read_bytes()))
    try:
        fuse_streams(["-"], TRUTH, str(tmp_path / "f.jsonl"),
                     progress=lambda done, total, note: calls.append((done, total)))
    finally:
        sys.stdin = old
    assert calls and all(total is None for _, total in calls)


def test_the_bar_shows_done_total_and_time_left(tmp_path, monkeypatch):
    screen = io.StringIO()
    monkeypatch.setattr(console, "console", Console(file=screen, force_terminal=True, width=160,
                                                    highlight=False))
    result = CliRunner().invoke(app, ["fuse", *map(str, STREAMS), "-e", str(TRUTH), "-o",
                                      str(tmp_path / "f.jsonl")])
    assert result.exit_code == 0, result.output
    text = re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", screen.getvalue())
    size = sum(s.stat().st_size for s in STREAMS) / 1e6
    assert re.search(rf"fusing .*\d+% +\d+\.\d/{size:.1f} MB +(\d:\d\d:\d\d|-:--:--) left",
                     text), text[-2000:]
    assert "frames, 2 people" in text


def test_inspect_reports_bytes(tmp_path):
    from kinfuse.inspect import inspect_path

    calls = []
    big = tmp_path / "s.bodies.jsonl"
    big.write_bytes(STREAMS[0].read_bytes())
    inspect_path(big, progress=lambda done, total=None: calls.append((done, total)))
    assert calls and all(total == big.stat().st_size for _, total in calls)
    assert [d for d, _ in calls] == sorted(d for d, _ in calls)


def test_record_knows_its_length_and_time_left():
    from kinfuse.record.playback import PlaybackBackend
    from kinfuse.record.sim import SimBackend

    assert SimBackend(scene="paper", seconds=3, depth=False).length_s == 3.0
    with PlaybackBackend([SAMPLE / "sensor0.mkv"], body_tracking=False) as b:
        assert 19.5 < b.length_s < 20.5  # 20 s of IMU (depth only in the last 6 s)
    assert time_left(5.0, 20.0, 2.5) == "5.0/20.0 s, 0:07 left"
    assert time_left(0.0, 20.0, 1.0) == "0.0/20.0 s"
    assert time_left(3.0, float("inf"), 1.0) == "3.0 s"
