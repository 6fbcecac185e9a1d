"""`fuse --lsl NAME`: an LSL inlet on this machine finds the Mocap stream with its channel
layout in the description, and its samples are the fused frames (metres); the marker stream
says who left. liblsl runs with examples/lsl_local.cfg (LSLAPICFG): streams resolved on this
machine and 127.0.0.1 only, IPv4 only, so nothing leaves the machine."""

from __future__ import annotations

import os
import subprocess
import sys
import uuid
from pathlib import Path

import numpy as np
import orjson
import pytest

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "examples" / "lsl_local.cfg"
# liblsl reads its configuration at its first call: before pylsl is used in this process
os.environ["LSLAPICFG"] = str(CONFIG)
pylsl = pytest.importorskip("pylsl", reason="pylsl (kinfuse[bridges]) is not installed")
try:
    pylsl.library_version()
except Exception as e:  # noqa: BLE001 - a wheel without a liblsl for this machine
    pytest.skip(f"pylsl's liblsl does not load here: {e}", allow_module_level=True)

from kinfuse.io.fused import FusedReader  # noqa: E402
from kinfuse.skeleton import K4ABT32  # noqa: E402

J = K4ABT32.n_joints


def _streams(tmp_path: Path, frames: int = 60) -> list[str]:
    out = []
    for p in sorted((ROOT / "sample_data").glob("*.bodies.jsonl")):
        q = tmp_path / p.name
        q.write_text("".join(p.read_text().splitlines(keepends=True)[:frames + 1]))
        out.append(str(q))
    return out


def _resolve(prop: str, value: str, proc) -> pylsl.StreamInfo:
    while True:  # until the fuse has made its outlet (at its first frame) or ended
        found = pylsl.resolve_byprop(prop, value, timeout=1.0)
        if found:
            return found[0]
        assert proc.poll() is None, proc.stderr.read()


def test_an_inlet_gets_the_mocap_stream_its_layout_and_the_events(tmp_path):
    name = f"kinfuse-test-{uuid.uuid4().hex[:8]}"
    out = tmp_path / "fused.jsonl"
    # paced at half speed: 6 s for 3 s of recording, while this test connects its inlets
    proc = subprocess.Popen(
        [sys.executable, "-m", "kinfuse", "fuse", *_streams(tmp_path, 90), "-e",
         str(ROOT / "sample_data" / "truth" / "extrinsics.json"), "-o", str(out), "--lsl", name,
         "--lsl-slots", "3", "--speed", "0.5", "--lookahead", "0"],
        stderr=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    try:
        mocap = pylsl.StreamInlet(_resolve("name", name, proc))
        events = pylsl.StreamInlet(_resolve("name", f"{name}-events", proc))
        info = mocap.info(timeout=10)
        mocap.open_stream(timeout=10)
        events.open_stream(timeout=10)
        samples, marks = [], []
        while True:
            running = proc.poll() is None
            while (got := mocap.pull_sample(timeout=0.2 if running else 1.0))[0] is not None:
                samples.append(got[0])
            while (m := events.pull_sample(timeout=0.0 if running else 1.0))[0] is not None:
                marks.append(orjson.loads(m[0][0]))
            if not running:
                break
        assert proc.wait(30) == 0, proc.stderr.read()
        stderr = proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert info.type() == "Mocap" and info.channel_count() == 3 * J * 3
    assert info.nominal_srate() == pytest.approx(30.0)
    channels = info.desc().child("channels")
    ch, labels = channels.child("channel"), []
    while not ch.empty():
        labels.append((ch.child_value("label"), ch.child_value("marker"), ch.child_value("type"),
                       ch.child_value("unit"), ch.child_value("object")))
        ch = ch.next_sibling()
    assert len(labels) == 3 * J * 3
    assert labels[0] == ("P0_PELVIS_X", "PELVIS", "PositionX", "meters", "person0")
    assert labels[J * 3 + 5] == ("P1_SPINE_NAVEL_Z", "SPINE_NAVEL", "PositionZ", "meters",
                                 "person1")
    assert info.desc().child("kinfuse").child_value("joint_set") == "k4abt32"

    with FusedReader(out) as r:
        frames = list(r)
    assert f"LSL {name}: {len(frames)} Mocap samples" in stderr
    # every sample received is a fused frame, in order, each person in their slot (the
    # documented rule: the lowest free slot on entering, kept until unseen for a second)
    expected, slot_of, last_seen = [], {}, {}
    for f in frames:
        t = f.timestamp_usec
        for pid in f.ids.tolist():
            if pid not in last_seen:
                free = sorted(set(range(3)) - set(slot_of.values()))
                if free:
                    slot_of[pid] = free[0]
            last_seen[pid] = t
        for pid in [p for p, seen in last_seen.items() if t - seen >= 1_000_000]:
            del last_seen[pid]
            slot_of.pop(pid, None)
        e = np.full((3, J, 3), np.nan)
        for i, pid in enumerate(f.ids.tolist()):
            if pid in slot_of:
                e[slot_of[pid]] = f.positions_mm[i] / 1000.0
        expected.append(e)
    for m in marks:  # the events received say the same slots
        if m["event"] == "person_entered":
            assert slot_of.get(m["id"], -1) == m["slot"] or m["slot"] == -1
    assert len(samples) >= 10
    k = 0
    for s in samples:
        s = np.array(s, np.float64).reshape(3, J, 3)
        while not (np.array_equal(np.isnan(s), np.isnan(expected[k]))
                   and np.nanmax(np.abs(s - expected[k]), initial=0.0) <= 1e-4):
            k += 1
            assert k < len(frames), "a sample that is no fused frame in order"
        k += 1
    left = [m for m in marks if m["event"] == "person_left"]
    last_ids = set(frames[-1].ids.tolist())
    assert last_ids and last_ids <= {m["id"] for m in left}  # everyone leaves at the end
