"""Scoring is independent of which world frame the fused file uses."""

from pathlib import Path

import numpy as np
import pytest

from kinfuse.fuse import fuse_streams
from kinfuse.geometry import make_transform
from kinfuse.io.extrinsics import Extrinsics, read_extrinsics
from kinfuse.score import score_fused

SAMPLE = Path(__file__).parent.parent / "sample_data"


@pytest.mark.skipif(not (SAMPLE / "session.json").exists(), reason="sample_data not generated")
def test_mpjpe_is_the_same_in_a_moved_world(tmp_path):
    truth = read_extrinsics(SAMPLE / "truth" / "extrinsics.json")
    c, s = np.cos(0.7), np.sin(0.7)
    moved_world = make_transform([[c, -s, 0], [s, c, 0], [0, 0, 1]], [1234.0, -567.0, 89.0])
    moved = Extrinsics({k: moved_world @ T for k, T in truth.sensor_to_world.items()},
                       {"frame": "floor", "up": "z", "reference": "sensor0"})
    streams = sorted(SAMPLE.glob("*.bodies.jsonl"))
    figures = []
    for name, ext in (("true", truth), ("moved", moved)):
        out = tmp_path / f"{name}.jsonl"
        fuse_streams(streams, ext, out)
        figures.append(score_fused(out, SAMPLE))
    assert figures[0]["mpjpe_fused_mm"] < 60
    assert figures[1]["mpjpe_fused_mm"] == pytest.approx(figures[0]["mpjpe_fused_mm"], abs=0.05)
    assert figures[1]["duplicate_rate"] == figures[0]["duplicate_rate"]
