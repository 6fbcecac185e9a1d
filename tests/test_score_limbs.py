"""Scoring limb stability, jitter and the trackers' own mirrored rate against ground truth."""

from __future__ import annotations

import json

import numpy as np
import pytest
from synthetic import rest_pose

from kinfuse.io.bodies_jsonl import BodiesJsonlWriter
from kinfuse.io.extrinsics import Extrinsics, write_extrinsics
from kinfuse.io.fused import FusedFrame, FusedJsonlWriter
from kinfuse.io.truth import TruthFrame, TruthWriter
from kinfuse.score import score_fused
from kinfuse.skeleton import K4ABT32, BodyFrame

J = K4ABT32.n_joints
N = 90
PERIOD = 33_333
LIMB_ENDS = [K4ABT32.index(n) for n in ("ANKLE_LEFT", "ANKLE_RIGHT", "WRIST_LEFT", "WRIST_RIGHT")]
MIRRORED_FRAMES = range(20, 35)  # s1 reports the person mirrored here


def _truth(k):
    return rest_pose() + [k * 10.0, 0, 0]  # walking 0.3 m/s along x


def _noisy(pos, rng, sigma):
    out = pos.copy()
    out[LIMB_ENDS] += rng.normal(0, sigma, (len(LIMB_ENDS), 3))
    return out


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """One person seen by s0 (limb ends 8 mm noisy) and s1 (16 mm, and mirrored a while)."""
    d = tmp_path_factory.mktemp("limbs")
    (d / "truth").mkdir()
    with TruthWriter(d / "truth" / "people.jsonl", ["s0", "s1"], [1]) as w:
        for k in range(N):
            w.write(TruthFrame(k * PERIOD, np.array([1]), _truth(k)[None], [{"s0": 3, "s1": 4}]))
    write_extrinsics(d / "truth" / "extrinsics.json", Extrinsics({"s0": np.eye(4), "s1": np.eye(4)}))
    rng = np.random.default_rng(0)
    for sensor, bid, sigma in (("s0", 3, 8.0), ("s1", 4, 16.0)):
        with BodiesJsonlWriter(d / f"{sensor}.bodies.jsonl", sensor) as w:
            for k in range(N):
                pos = _noisy(_truth(k), rng, sigma)
                if sensor == "s1" and k in MIRRORED_FRAMES:
                    pos = pos[K4ABT32.mirror]
                w.write(BodyFrame(k * PERIOD, k, np.array([bid]), pos[None],
                                  np.tile([1.0, 0, 0, 0], (1, J, 1)), np.full((1, J), 2, np.uint8)))
    (d / "session.json").write_text(json.dumps({"truth": {
        "people": "truth/people.jsonl", "extrinsics": "truth/extrinsics.json"}}))
    return d


def _fused(path, positions):
    w = FusedJsonlWriter(path, K4ABT32, ["s0", "s1"])
    for k, pos in enumerate(positions):
        w.write(FusedFrame(k * PERIOD, np.array([1]), pos[None], np.tile([1.0, 0, 0, 0], (1, J, 1)),
                           np.full((1, J), 2, np.uint8), [[("s0", 3, False), ("s1", 4, False)]],
                           np.zeros(1, bool), np.zeros(1, bool)))
    w.commit()
    return path


def test_a_steady_fused_body_beats_both_sensors(session, tmp_path):
    rng = np.random.default_rng(1)
    f = score_fused(_fused(tmp_path / "f.jsonl", [_noisy(_truth(k), rng, 4.0) for k in range(N)]),
                    session)
    assert f["shin_std_ratio"] < 0.8 and f["forearm_std_ratio"] < 0.8
    stds = f["bone_std_mm"]["shin_left"]
    assert stds["fused"] < stds["s0"] < stds["s1"]
    assert f["jitter_fused_mm"] < f["jitter_single_mm"]["s0"] < f["jitter_single_mm"]["s1"]
    assert f["jitter_ratio"] == pytest.approx(f["jitter_fused_mm"] / f["jitter_single_mm"]["s0"],
                                              rel=1e-3)
    assert f["jitter_ratio"] < 0.8
    assert f["mirrored_rate"] == 0
    assert f["mirrored_single_rate"]["s0"] == 0
    assert f["mirrored_single_rate"]["s1"] == pytest.approx(len(MIRRORED_FRAMES) / N, abs=1e-4)


def test_a_wobbling_shin_and_a_shaking_wrist_are_seen(session, tmp_path):
    """The fused left ankle slides 40 mm along the shin every other frame: the shin's length
    varies more than in either sensor, and the ankle jitters; the forearms stay steady."""
    frames = []
    for k in range(N):
        pos = _truth(k)
        if k % 2:
            knee, ankle = K4ABT32.index("KNEE_LEFT"), K4ABT32.index("ANKLE_LEFT")
            u = pos[ankle] - pos[knee]
            pos[ankle] += 40.0 * u / np.linalg.norm(u)
        frames.append(pos)
    f = score_fused(_fused(tmp_path / "f.jsonl", frames), session)
    assert f["shin_std_ratio"] > 1.1
    assert f["forearm_std_ratio"] < 0.2  # exactly the truth's forearms
    assert f["jitter_fused_mm"] > 0  # the ankle's second difference is 80 mm every frame
    assert f["bone_std_mm"]["shin_left"]["fused"] == pytest.approx(20.0, abs=0.5)
