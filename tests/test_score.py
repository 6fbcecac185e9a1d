"""Scoring fused output against ground truth, and CI gates."""

from __future__ import annotations

import json

import numpy as np
import pytest
from synthetic import rest_pose

from kinfuse.errors import FormatError, UsageError
from kinfuse.io.bodies_jsonl import BodiesJsonlWriter
from kinfuse.io.extrinsics import Extrinsics, write_extrinsics
from kinfuse.io.fused import FusedFrame, FusedJsonlWriter
from kinfuse.io.truth import TruthFrame, TruthWriter
from kinfuse.score import check_gates, score_fused, session_files
from kinfuse.skeleton import K4ABT32, BodyFrame

J = K4ABT32.n_joints
N = 60  # frames, 2 s at 30 Hz
PEOPLE = {1: np.array([1000.0, 0, 0]), 2: np.array([-1000.0, 0, 0])}


def _truth(t):
    return {pid: rest_pose() + off + [t / 1e4, 0, 0] for pid, off in PEOPLE.items()}


@pytest.fixture
def session(tmp_path):
    """Person 1 seen by s0 (body 1) and s1 (body 7), person 2 by s0 only (body 2). Both
    sensors sit at the world origin and report every joint 10 mm off in x."""
    (tmp_path / "truth").mkdir()
    with TruthWriter(tmp_path / "truth" / "people.jsonl", ["s0", "s1"], [1, 2]) as w:
        for k in range(N):
            t = k * 33_333
            pos = _truth(t)
            w.write(TruthFrame(t, np.array([1, 2]), np.stack([pos[1], pos[2]]),
                               [{"s0": 1, "s1": 7}, {"s0": 2}]))
    write_extrinsics(tmp_path / "truth" / "extrinsics.json",
                     Extrinsics({"s0": np.eye(4), "s1": np.eye(4)}))
    for sensor, bodies in (("s0", {1: 1, 2: 2}), ("s1", {7: 1})):
        with BodiesJsonlWriter(tmp_path / f"{sensor}.bodies.jsonl", sensor) as w:
            for k in range(N):
                t = k * 33_333
                pos = _truth(t)
                ids = list(bodies)
                P = np.stack([pos[bodies[b]] for b in ids]) + [10.0, 0, 0]
                w.write(BodyFrame(t, k, np.array(ids), P, np.tile([1.0, 0, 0, 0], (len(ids), J, 1)),
                                  np.full((len(ids), J), 2, np.uint8)))
    (tmp_path / "session.json").write_text(json.dumps({"truth": {
        "people": "truth/people.jsonl", "extrinsics": "truth/extrinsics.json"}}))
    return tmp_path


def _write_fused(path, frames):
    with_ = FusedJsonlWriter(path, K4ABT32, ["s0", "s1"])
    for t, bodies in frames:
        ids = np.array([b[0] for b in bodies], np.int64)
        pos = np.stack([b[1] for b in bodies]) if bodies else np.zeros((0, J, 3))
        P = len(bodies)
        with_.write(FusedFrame(t, ids, pos, np.tile([1.0, 0, 0, 0], (P, J, 1)),
                               np.full((P, J), 2, np.uint8),
                               [[(s, b, False) for s, b in x[2]] for x in bodies],
                               np.array([len(x[2]) == 1 for x in bodies], bool),
                               np.zeros(P, bool)))
    with_.commit()


def _perfect(k, t):
    pos = _truth(t)
    return [(10, pos[1] + [3.0, 4.0, 0], [("s0", 1), ("s1", 7)]), (20, pos[2], [("s0", 2)])]


def test_perfect_output_scores_clean(session, tmp_path):
    _write_fused(tmp_path / "f.jsonl", [(k * 33_333, _perfect(k, k * 33_333)) for k in range(N)])
    f = score_fused(tmp_path / "f.jsonl", session)
    assert f["frames"] == N and f["person_frames"] == 2 * N
    assert f["multi_sensor_person_frames"] == N
    assert f["duplicate_rate"] == f["missed_rate"] == f["wrong_merge_rate"] == 0
    assert f["merge_recall"] == 1 and f["id_switches"] == 0
    assert f["mpjpe_fused_mm"] == pytest.approx(2.5, abs=0.05)  # person 1 (3, 4, 0) mm off
    assert f["mpjpe_single_mm"] == pytest.approx(10.0)
    assert f["mpjpe_single_per_sensor_mm"] == {"s0": pytest.approx(10.0), "s1": pytest.approx(10.0)}
    assert f["mpjpe_ratio"] == pytest.approx(0.25, abs=0.01)
    assert f["person_minutes"] == pytest.approx(2 * N / 30 / 60, rel=0.02)


def test_each_kind_of_mistake_is_counted(session, tmp_path):
    frames = []
    for k in range(N):
        t = k * 33_333
        pos = _truth(t)
        bodies = _perfect(k, t)
        if k < 6:  # person 1 output twice: once per sensor
            bodies = [(10, pos[1], [("s0", 1)]), (11, pos[1], [("s1", 7)]), bodies[1]]
        elif k < 9:  # person 2 missed
            bodies = bodies[:1]
        elif k == 9:  # both people merged into one body
            bodies = [(10, pos[1], [("s0", 1), ("s1", 7), ("s0", 2)])]
        elif k >= 30:  # person 1 changes id half way
            bodies = [(12,) + bodies[0][1:], bodies[1]]
        frames.append((t, bodies))
    _write_fused(tmp_path / "f.jsonl", frames)
    f = score_fused(tmp_path / "f.jsonl", session)
    seen = 2 * N
    assert f["duplicate_rate"] == pytest.approx(6 / seen)
    assert f["missed_rate"] == pytest.approx(3 / seen)
    assert f["wrong_merge_rate"] == pytest.approx(2 / seen)  # both people, in frame 9
    assert f["merge_recall"] == pytest.approx((N - 6) / N)
    assert f["id_switches"] == 1
    assert f["id_switches_per_person_minute"] == pytest.approx(1 / f["person_minutes"], rel=0.01)


def test_flips_and_mirrored_output(session, tmp_path):
    frames = []
    for k in range(N):
        t = k * 33_333
        bodies = _perfect(k, t)
        if k < 10:  # person 2 reported mirrored: the fused skeleton has left and right swapped
            bodies[1] = (20, bodies[1][1][K4ABT32.mirror], bodies[1][2])
        frames.append((t, bodies))
    _write_fused(tmp_path / "f.jsonl", frames)
    f = score_fused(tmp_path / "f.jsonl", session)
    assert f["mirrored_rate"] == pytest.approx(10 / (2 * N))


def test_gates():
    figures = {"duplicate_rate": 0.01, "merge_recall": 0.99, "mpjpe_ratio": float("nan"),
               "note": "text"}
    assert check_gates(figures, ["duplicate_rate<0.005", "merge_recall < 0.98"]) == []
    failed = check_gates(figures, ["duplicate_rate>0.005", "merge_recall>=0.99"])
    assert failed == ["duplicate_rate>0.005 (duplicate_rate = 0.01)",
                      "merge_recall>=0.99 (merge_recall = 0.99)"]
    assert check_gates(figures, ["mpjpe_ratio>0.65"])  # NaN: cannot be shown to pass
    with pytest.raises(UsageError, match="unknown figure 'dup'"):
        check_gates(figures, ["dup>1"])
    with pytest.raises(UsageError, match="NAME OP NUMBER"):
        check_gates(figures, ["duplicate_rate is big"])


def test_session_without_truth(tmp_path):
    with pytest.raises(FormatError, match="no ground truth"):
        session_files(tmp_path)
    with pytest.raises(FormatError, match="not a session directory"):
        session_files(tmp_path / "missing")


def test_fused_file_checked(session, tmp_path):
    bad = tmp_path / "f.jsonl"
    bad.write_text('{"kinfuse": "bodies", "version": 1}\n')
    with pytest.raises(FormatError, match="fused"):
        score_fused(bad, session)


def test_session_json_of_the_session_writer(session):
    """record's session.json lists sensors with their body stream files."""
    (session / "s0.bodies.jsonl").rename(session / "north.jsonl")
    (session / "session.json").write_text(json.dumps({
        "kinfuse": "session", "sensors": [{"id": "s0", "bodies": "north.jsonl"},
                                          {"id": "s1", "bodies": "s1.bodies.jsonl"}],
        "truth": {"people": "truth/people.jsonl", "extrinsics": "truth/extrinsics.json"}}))
    files = session_files(session)
    assert files["streams"] == {"s0": session / "north.jsonl", "s1": session / "s1.bodies.jsonl"}
