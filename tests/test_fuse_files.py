"""A fuse of files runs in one process (benchmarks/DECISIONS.md: reading and writing processes
beside it did not pay their complexity): errors come as they are raised, a stop ends the run with
the frames so far, and nothing is kept of a failed run."""

from __future__ import annotations

import os

import numpy as np
import orjson
import pytest

from kinfuse.errors import FormatError, OutputError
from kinfuse.fuse import fuse_streams
from kinfuse.io.extrinsics import write_extrinsics
from kinfuse.record.sim import simulate
from tests.support import write_body_streams


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """Two sensors facing each other, three people, the simulator's realistic tracker."""
    d = tmp_path_factory.mktemp("files")
    sim = simulate("facing", seed=2, seconds=8.0, depth=False, people=3, tracking="realistic")
    paths = write_body_streams(sim, d)
    write_extrinsics(d / "floor.json", sim.extrinsics)
    return d, paths


def test_a_large_input_is_fused_without_forking(session, tmp_path, monkeypatch):
    """Inputs of several MB once went to a reading and a writing process; none is started now."""
    d, paths = session
    big = []
    for p in paths:  # the same frames four times over, timestamps shifted: > 4 MB of input
        lines = p.read_bytes().splitlines(keepends=True)
        out = tmp_path / p.name
        span = 10_000_000
        chunks = [lines[0]]
        for k in range(4):
            for line in lines[1:]:
                rec = orjson.loads(line)
                rec["timestamp_usec"] += k * span
                rec["frame_id"] += k * 100_000
                chunks.append(orjson.dumps(rec) + b"\n")
        out.write_bytes(b"".join(chunks))
        big.append(out)
    assert sum(os.path.getsize(p) for p in big) > 4_000_000

    def no_fork():
        raise AssertionError("fuse forked a process")

    monkeypatch.setattr(os, "fork", no_fork)
    summary = fuse_streams(big, d / "floor.json", tmp_path / "fused.jsonl", check_time=False)
    assert summary.frames > 4 * 200 and summary.person_frames > 0


def test_a_bad_line_is_reported_as_it_is_read_and_nothing_is_kept(session, tmp_path):
    d, paths = session
    lines = paths[1].read_bytes().splitlines(keepends=True)
    lines[150] = b'{"timestamp_usec": 1, "bodies": [{"body_id": 1}]}\n'
    bad = tmp_path / paths[1].name
    bad.write_bytes(b"".join(lines))
    out = tmp_path / "fused.jsonl"
    with pytest.raises(FormatError) as e:
        fuse_streams([paths[0], bad], d / "floor.json", out)
    assert "line 151" in str(e.value) and str(bad) in str(e.value)
    assert not out.exists() and not list(tmp_path.glob("*partial*"))


def test_a_stop_ends_the_run_with_the_frames_so_far(session, tmp_path):
    d, paths = session
    calls = []

    def stop():
        calls.append(1)
        return len(calls) >= 40

    out = tmp_path / "stopped.jsonl"
    summary = fuse_streams(paths, d / "floor.json", out, stop=stop, lookahead_s=0)
    assert summary.interrupted and summary.frames == 40
    assert len(out.read_bytes().splitlines()) == 41  # the header and the frames fused


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_a_full_disk_is_an_output_error(session):
    d, paths = session
    with pytest.raises(OutputError) as e:
        fuse_streams(paths, d / "floor.json", "/dev/full")
    assert "/dev/full" in str(e.value)


def test_the_summary_counts_what_was_read(session, tmp_path):
    """The counts come from the objects that read (no copy back from another process)."""
    d, paths = session
    summary = fuse_streams(paths, d / "floor.json", tmp_path / "fused.jsonl")
    for p, s in zip(paths, ("sensor0", "sensor1"), strict=True):
        info = summary.sensors[s]
        assert info["frames"] == len(p.read_bytes().splitlines()) - 1
        assert info["bodies_used"] > 0 and info["path"] == str(p)
    assert np.isfinite(summary.duration_s) and summary.duration_s > 7
