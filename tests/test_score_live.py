"""A live output scored against ground truth (issue 20 item 4): its frames are on the fuser's
clock and carry each sensor's device timestamp (device_usec), which --truth lines up; a
comparison of nothing is an error (exit 1, one line) for every fused file, so that no
--fail-if gate passes on it."""

from __future__ import annotations

import orjson
import pytest
from typer.testing import CliRunner

from kinfuse.cli.app import app
from kinfuse.errors import ScoreError
from kinfuse.io.fused import FusedReader
from kinfuse.score import score_fused
from tests.live_procs import SAMPLE, STREAMS

WALL_USEC = 1_798_000_000_000_000  # a fuser's UTC clock, nowhere near device time


@pytest.fixture(scope="module")
def fused(tmp_path_factory):
    """sample_data fused as files, and the same frames as a live fuser writes them."""
    d = tmp_path_factory.mktemp("score_live")
    files = d / "files.jsonl"
    result = CliRunner().invoke(app, ["fuse", *map(str, STREAMS), "-e",
                                      str(SAMPLE / "truth" / "extrinsics.json"), "-o",
                                      str(files), "-q"])
    assert result.exit_code == 0, result.output
    lines = files.read_bytes().splitlines()
    header = {**orjson.loads(lines[0]), "rig": "lab", "clock": "fuser"}
    live, old = [orjson.dumps(header)], [orjson.dumps(header)]
    for line in lines[1:]:
        rec = orjson.loads(line)
        t = rec["timestamp_usec"]
        rec["timestamp_usec"] = WALL_USEC + t
        old.append(orjson.dumps(rec))  # a live file from before device_usec
        rec["device_usec"] = {"sensor0": t, "sensor1": t + 160}
        live.append(orjson.dumps(rec))
    (d / "live.jsonl").write_bytes(b"\n".join(live) + b"\n")
    (d / "old_live.jsonl").write_bytes(b"\n".join(old) + b"\n")
    (d / "empty.jsonl").write_bytes(lines[0] + b"\n")
    return d


def test_a_live_output_is_lined_up_by_its_device_times_and_scored(fused):
    live = score_fused(fused / "live.jsonl", SAMPLE)
    files = score_fused(fused / "files.jsonl", SAMPLE)
    assert live["person_frames"] > 0 and live["frames_without_truth"] == 0
    assert live["mpjpe_fused_mm"] == live["mpjpe_fused_mm"]  # a number
    for key in ("person_frames", "mpjpe_fused_mm", "duplicate_rate", "id_switches"):
        assert live[key] == files[key], key  # the same frames, the same figures
    with FusedReader(fused / "live.jsonl") as r:  # the reader keeps the device times
        first = next(iter(r))
    assert first.device_usec["sensor1"] == first.device_usec["sensor0"] + 160


@pytest.mark.parametrize("name, why", [("old_live.jsonl", "carry no device time"),
                                       ("empty.jsonl", "holds no frames")])
def test_comparing_nothing_is_an_error(fused, name, why):
    with pytest.raises(ScoreError, match=why):
        score_fused(fused / name, SAMPLE)


def test_a_gate_never_passes_on_an_empty_comparison(fused):
    result = CliRunner().invoke(app, ["inspect", str(fused / "old_live.jsonl"), "--truth",
                                      str(SAMPLE), "--fail-if", "duplicate_rate>0.005"])
    assert result.exit_code == 1, result.output
    errors = [x for x in result.output.splitlines() if x.startswith("error:")]
    assert len(errors) == 1 and "nothing to compare" in errors[0], result.output
    ok = CliRunner().invoke(app, ["inspect", str(fused / "live.jsonl"), "--truth", str(SAMPLE),
                                  "--fail-if", "duplicate_rate>0.5"])
    assert ok.exit_code == 0, ok.output
