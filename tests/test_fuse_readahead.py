"""Reading and writing in other processes (kinfuse.fuse.readahead, writebehind): the same output
byte for byte as in the fusing process alone, errors as they were raised, no process left
behind."""

from __future__ import annotations

import dataclasses
import os
import pickle
import signal

import numpy as np
import pytest

from kinfuse.errors import FormatError, KinfuseError, OutputError
from kinfuse.fuse import fuse_streams
from kinfuse.fuse.readahead import ReadAhead
from kinfuse.fuse.writebehind import WriteBehind, _packed, _unpacked
from kinfuse.io.bodies_jsonl import BodiesJsonlWriter
from kinfuse.io.extrinsics import Extrinsics, write_extrinsics
from kinfuse.io.fused import FusedFrame
from kinfuse.record.sim import simulate


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """Two sensors facing each other, three people, the simulator's realistic tracker (whole
    track flips, ghosts, id swaps and restarts): every branch of flip repair is taken."""
    d = tmp_path_factory.mktemp("readahead")
    sim = simulate("facing", seed=2, seconds=8.0, depth=False, people=3, tracking="realistic")
    paths = []
    for s in sim.sensor_ids:
        paths.append(d / f"{s}.bodies.jsonl")
        with BodiesJsonlWriter(paths[-1], s) as w:
            for f in sim.bodies(s):
                w.write(f)
    write_extrinsics(d / "floor.json", sim.extrinsics)
    ref = sim.sensor_ids[0]
    to_ref = np.linalg.inv(sim.extrinsics.sensor_to_world[ref])
    # the reference camera's frame as the world: no known up (it is estimated from the people)
    write_extrinsics(d / "sensor.json", Extrinsics(
        {s: to_ref @ T for s, T in sim.extrinsics.sensor_to_world.items()},
        {"frame": "sensor", "units": "mm", "reference": ref}))
    return d, paths


@pytest.mark.parametrize("world", ["floor", "sensor"])
@pytest.mark.parametrize("matcher, suffix", [("tracked", "jsonl"), ("tracked", "mcap"),
                                             ("paper", "jsonl")])
def test_the_output_is_the_same_byte_for_byte(session, tmp_path, world, matcher, suffix):
    d, paths = session
    outs, summaries = [], []
    for parallel in (False, True):
        out = tmp_path / f"{parallel}.{suffix}"
        summaries.append(fuse_streams(paths, d / f"{world}.json", out, matcher=matcher,
                                      with_inputs=suffix == "mcap", read_ahead=parallel))
        outs.append(out.read_bytes())
    assert summaries[0].person_frames > 400 and summaries[0].relabelled_bodies > 0
    assert outs[0] == outs[1]
    # the counts the reading process made come back (timelines, filter, clock, warnings)
    a, b = (dataclasses.asdict(s) for s in summaries)
    assert a.pop("output") != b.pop("output") and a == b


def test_a_bad_line_is_reported_as_it_is_read_and_nothing_is_kept(session, tmp_path):
    d, paths = session
    lines = paths[1].read_bytes().splitlines(keepends=True)
    lines[150] = b'{"timestamp_usec": 1, "bodies": [{"body_id": 1}]}\n'
    bad = tmp_path / paths[1].name
    bad.write_bytes(b"".join(lines))
    messages = []
    for parallel in (False, True):
        out = tmp_path / f"{parallel}.jsonl"
        with pytest.raises(FormatError) as e:
            fuse_streams([paths[0], bad], d / "floor.json", out, read_ahead=parallel)
        messages.append(str(e.value))
        assert not out.exists() and not list(tmp_path.glob("*partial*"))
    assert messages[0] == messages[1] and "line 151" in messages[0]


def test_a_stop_ends_the_run_with_the_frames_so_far(session, tmp_path):
    d, paths = session
    calls = []

    def stop():
        calls.append(1)
        return len(calls) >= 40

    out = tmp_path / "stopped.jsonl"
    summary = fuse_streams(paths, d / "floor.json", out, read_ahead=True, stop=stop,
                           lookahead_s=0)
    assert summary.interrupted and summary.frames == 40
    assert len(out.read_bytes().splitlines()) == 41  # the header and the frames fused


def _children() -> set[int]:
    with open(f"/proc/{os.getpid()}/task/{os.getpid()}/children") as f:
        return {int(p) for p in f.read().split()}


def test_leaving_early_stops_the_child():
    before = _children()
    with ReadAhead(lambda: iter(range(10**9)), lambda: None) as items:
        it = iter(items)
        assert [next(it) for _ in range(3)] == [0, 1, 2]
        assert len(_children() - before) == 1
    assert _children() == before  # killed and reaped


def test_the_items_and_the_final_value_come_through():
    state = {"n": 0}

    def produce():
        for i in range(100):
            state["n"] += 1
            yield i, np.full(3, float(i))

    with ReadAhead(produce, lambda: dict(state)) as child:
        got = list(child)
        assert child.final == {"n": 100}
    assert [i for i, _ in got] == list(range(100)) and got[-1][1].tolist() == [99.0] * 3


def test_a_bug_in_the_child_carries_its_traceback():
    def produce():
        yield 1
        raise ValueError("broken reader")

    with ReadAhead(produce, lambda: None) as child, pytest.raises(ValueError) as e:
        list(child)
    assert "broken reader" in str(e.value)
    assert any("in the reading process" in n and "produce" in n for n in e.value.__notes__)


def test_a_child_that_dies_is_an_error_not_a_hang():
    def produce():
        yield 1
        os.kill(os.getpid(), signal.SIGKILL)
        yield 2

    with ReadAhead(produce, lambda: None) as child, pytest.raises(KinfuseError,
                                                                  match="ended unexpectedly"):
        list(child)


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_a_full_disk_is_the_same_error_with_a_reading_process(session):
    d, paths = session
    messages = []
    for parallel in (False, True):
        with pytest.raises(OutputError) as e:
            fuse_streams(paths, d / "floor.json", "/dev/full", read_ahead=parallel)
        messages.append(str(e.value))
    assert messages[0] == messages[1] and "/dev/full" in messages[0]



def test_writing_behind_commits_or_abandons_in_the_child(tmp_path):
    done = tmp_path / "done"

    def sink(name):
        out = tmp_path / name

        def write(item):
            with out.open("a") as f:
                f.write(f"{item}\n")

        return WriteBehind(write, lambda: done.write_text(name),
                           lambda: out.unlink(missing_ok=True))

    before = _children()
    w = sink("kept")
    for i in range(100):
        w.put(i)
    w.finish()
    assert (tmp_path / "kept").read_text().split() == [str(i) for i in range(100)]
    assert done.read_text() == "kept"
    w = sink("dropped")
    for i in range(40):
        w.put(i)
    w.abort()
    assert not (tmp_path / "dropped").exists() and done.read_text() == "kept"
    assert _children() == before


def test_an_error_in_the_writing_process_comes_back_and_nothing_is_kept(tmp_path):
    abandoned = tmp_path / "abandoned"

    def write(item):
        if item == 50:
            raise OSError(28, "No space left on device")

    w = WriteBehind(write, lambda: None, lambda: abandoned.touch())
    with pytest.raises(OSError, match="No space"):
        for i in range(200):
            w.put(i)
        w.finish()
    assert abandoned.exists()



def test_fused_frames_cross_to_the_writing_process_unchanged():
    rng = np.random.default_rng(0)
    f = FusedFrame(123, np.array([4, 9]), rng.normal(size=(2, 32, 3)),
                   rng.normal(size=(2, 32, 4)), rng.integers(0, 4, (2, 32)).astype(np.uint8),
                   [[("a", 1, False)], [("a", 2, True), ("b", 7, False)]],
                   np.array([True, False]), np.array([False, True]))
    g = _unpacked(pickle.loads(pickle.dumps(_packed(f))))
    assert g.timestamp_usec == 123 and g.sources == f.sources
    for name in ("ids", "positions_mm", "quat_wxyz", "confidence", "isolated", "relabelled"):
        a, b = getattr(f, name), getattr(g, name)
        assert a.dtype == b.dtype and a.shape == b.shape and (a == b).all()
