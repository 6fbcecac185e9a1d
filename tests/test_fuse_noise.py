"""Merge weights from each sensor's observed jitter (kinfuse.fuse.noise), and the simulator's
real-like noise (issue 20: fused wrists jittered more than the steadier real sensor's)."""

from __future__ import annotations

import numpy as np
import pytest

from kinfuse.fuse.limbs import limb_chains
from kinfuse.fuse.merge import Merger
from kinfuse.fuse.noise import JitterTable
from kinfuse.fuse.world import Observations
from kinfuse.skeleton import K4ABT32

J = K4ABT32.n_joints
WRIST = K4ABT32.index("WRIST_LEFT")
_SIG = np.array([2.0, 20.0])[:, None, None]  # a steady and a noisy sensor


def _second_diff(x: np.ndarray) -> float:
    return float(np.linalg.norm(x[2:] - 2 * x[1:-1] + x[:-2], axis=-1).mean())


def _merge_unequal(merger: Merger, frames=300, sigmas=(4.0, 12.0), seed=0):
    """Two sensors report one person waving an arm, both MEDIUM everywhere, sensor 1 three
    times as noisy as sensor 0 (white noise; each with its own constant offset, as real
    trackers place joints differently). Returns the fused wrist track and each sensor's."""
    from synthetic import rest_pose

    rng = np.random.default_rng(seed)
    prev = None
    fused, own = [], [[], []]
    offsets = rng.normal(0, 15.0, (2, J, 3))
    for k in range(frames):
        truth = rest_pose()
        truth[WRIST] += [200.0 * np.sin(k / 20.0), 0.0, 100.0 * np.cos(k / 25.0)]
        pos = np.stack([truth + offsets[s] + rng.normal(0, sigmas[s], (J, 3)) for s in (0, 1)])
        obs = Observations(np.array([0, 1]), np.array([7, 3]), pos,
                           np.tile([1.0, 0, 0, 0], (2, J, 1)), np.full((2, J), 2, np.uint8),
                           np.zeros(2, bool))
        ref = prev if prev is not None else np.zeros((1, J, 3))
        out, _, _ = merger.merge(obs, np.array([[0, 1]]), ref, np.array([prev is not None]))
        prev = out
        fused.append(out[0, WRIST])
        for s in (0, 1):
            own[s].append(pos[s, WRIST])
    return np.array(fused), np.array(own)


def test_a_much_noisier_sensor_does_not_make_the_fusion_jitter():
    """Equal confidences, one sensor three times as noisy: the confidence-weighted mean jitters
    more than the steadier sensor alone (sqrt(1 + 9) / 2 = 1.6x for white noise: the defect of
    issue 20); with each sensor weighed by its observed jitter it jitters less."""
    plain, own = _merge_unequal(Merger(chains=limb_chains(K4ABT32), observed_noise=False))
    steadier = min(_second_diff(own[0]), _second_diff(own[1]))
    assert _second_diff(plain) > 1.2 * steadier  # the defect, reproduced
    weighed, _ = _merge_unequal(Merger(chains=limb_chains(K4ABT32)))
    assert _second_diff(weighed[60:]) <= 1.0 * steadier


def test_equally_noisy_sensors_keep_nearly_equal_weights():
    table = JitterTable(J)
    rng = np.random.default_rng(1)
    for _ in range(200):
        X = rng.normal(0, 5.0, (2, J, 3))
        rows = table.observe(np.array([0, 1]), np.array([1, 1]), X, np.full((2, J), 2, np.uint8),
                             np.zeros(2, bool))
    f = table.factors(rows, np.array([[0, 1]]))
    assert f is not None and np.allclose(f.sum(1), 2.0)
    assert np.median(np.abs(f - 1.0)) < 0.1


def test_young_bodies_and_relabelled_ones_start_again():
    """A body's first frames say nothing: factor 1 until every member has `mature` samples; a
    relabelling (left and right swapped) breaks its positions' sequence, not its estimate."""
    table = JitterTable(J, mature=10)
    rng = np.random.default_rng(2)
    C = np.full((2, J), 2, np.uint8)
    members = np.array([[0, 1]])
    for _ in range(11):  # samples start at the third frame: 9 after 11
        X = rng.normal(0, 1.0, (2, J, 3)) * _SIG
        rows = table.observe(np.array([0, 1]), np.array([1, 1]), X, C, np.zeros(2, bool))
        assert table.factors(rows, members) is None
    for _ in range(3):
        X = rng.normal(0, 1.0, (2, J, 3)) * _SIG
        rows = table.observe(np.array([0, 1]), np.array([1, 1]), X, C, np.zeros(2, bool))
    f = table.factors(rows, members)
    assert f is not None and (f[0, 0] > 1.5 * f[0, 1]).all()  # the steady one weighs more
    n, var = table.n[rows].copy(), table.var[rows[0]].copy()
    flipped = rng.normal(0, 1.0, (2, J, 3)) * _SIG + 500.0  # the labels swapped
    table.observe(np.array([0, 1]), np.array([1, 1]), flipped, C, np.array([True, False]))
    assert table.n[rows[0]] == n[0] and table.n[rows[1]] == n[1] + 1
    assert (table.var[rows[0]] == var).all()  # the jump did not count


def test_the_table_forgets_bodies_long_gone():
    table = JitterTable(J, capacity=4)
    C = np.full((1, J), 2, np.uint8)
    for k in range(2000):  # a new body id every 100 frames
        table.observe(np.array([0]), np.array([k // 100]), np.zeros((1, J, 3)), C,
                      np.zeros(1, bool))
    assert len(table.rows) <= 5 and len(table.last1) <= 16


def test_paper_exact_merge_keeps_the_paper_weights():
    """observed_noise=False (--paper-exact): the plain confidence-weighted mean."""
    fused, own = _merge_unequal(Merger(iterations=0, ref_weight=0.0, observed_noise=False),
                                frames=80)
    assert np.allclose(fused, own.mean(0))


# -- the simulator's real-like noise (kinfuse.record.sim.tracking.REAL_NOISE) ------------------


def _errors(tracking, seconds=4.0, seed=3, scene="exercise"):
    """Per sensor, reported - true joint positions (frames, J, 3) in the sensor frame, for the
    one person of the scene, over the frames every sensor reports them."""
    from kinfuse.geometry import apply_transform
    from kinfuse.record.sim import simulate

    sim = simulate(scene, seed=seed, seconds=seconds, depth=False, tracking=tracking)
    out = {}
    for s in sim.sensor_ids:
        T = np.linalg.inv(sim.extrinsics.sensor_to_world[s])
        errs = []
        for f, tf in zip(sim.bodies(s), sim.truth, strict=True):
            if f.n_bodies and s in tf.sources[0]:
                k = list(f.ids).index(tf.sources[0][s])
                errs.append(f.positions_mm[k] - apply_transform(T, tf.positions_mm[0]))
        out[s] = np.array(errs)
    return out


def test_one_sensor_much_noisier():
    e = _errors("noisy1")
    ratio = _second_diff(e["sensor1"]) / _second_diff(e["sensor0"])
    basic = _errors("basic")
    same = _second_diff(basic["sensor1"]) / _second_diff(basic["sensor0"])
    assert ratio > 2.0 and 0.7 < same < 1.4


def test_correlated_noise_wanders_more_than_it_jitters():
    """Real trackers smooth: their errors wander over a few frames, so the frame-to-frame
    second difference is small next to the error itself (white noise: sqrt(6) its sigma)."""
    for name, lo, hi in (("correlated", 0.0, 0.8), ("basic", 1.0, np.inf)):
        e = _errors(name)["sensor0"]
        e = e - e.mean(0)  # the constant part is bias
        per_axis = float(np.sqrt(np.mean(np.square(e[2:] - 2 * e[1:-1] + e[:-2]))))
        assert lo <= per_axis / float(np.sqrt(np.mean(np.square(e - e.mean(0))))) < hi, name


def test_grazing_view_is_noisier_than_the_frontal_one():
    """The grazing scene's person faces sensor0 and is side-on to sensor1: with the grazing
    model sensor1's jitter grows well beyond sensor0's."""
    e = _errors("grazing", scene="grazing")
    ratio = _second_diff(e["sensor1"][:, WRIST]) / _second_diff(e["sensor0"][:, WRIST])
    assert ratio > 1.8


@pytest.mark.parametrize("name", ["hetero", "biased", "reallike"])
def test_real_like_presets_leave_the_other_draws_alone(name):
    """The real-like noise draws from its own generator: confidences and ids are the basic
    model's (or the realistic effects' where a preset switches those on), the positions not."""
    from kinfuse.record.sim import simulate

    kw = dict(seed=4, seconds=1.0, depth=False)
    a, b = simulate("exercise", tracking="basic", **kw), simulate("exercise", tracking=name, **kw)
    fa, fb = a.bodies("sensor0"), b.bodies("sensor0")
    assert [f.ids.tolist() for f in fa] == [f.ids.tolist() for f in fb]
    assert not np.allclose(fa[-1].positions_mm, fb[-1].positions_mm)
    if name != "reallike":
        assert all((x.confidence == y.confidence).all() for x, y in zip(fa, fb, strict=True))


def test_fused_wrists_no_jumpier_than_the_steadier_sensor_with_one_noisy_sensor(tmp_path):
    """The exercise rig with sensor1 2.5x as noisy (tracking "noisy1"), fused as `fuse` does:
    every wrist and ankle jitters no more than the steadier sensor's, every limb varies no
    more than 1.1x (with the confidence weights alone the wrists jittered 1.05-1.12x, issue 20)."""
    from benchmarks.bench_fuse import _write_sim_session
    from benchmarks.fuse_steady import steadiness
    from kinfuse.fuse import fuse_streams

    paths = _write_sim_session("exercise", 12.0, 1, tmp_path, tracking="noisy1")
    out = tmp_path / "fused.jsonl"
    fuse_streams(paths, tmp_path / "truth" / "extrinsics.json", out)
    got = steadiness(out, tmp_path)
    assert {k for k in got if k.startswith("jitter")} == {
        "jitter_wrist_left", "jitter_wrist_right", "jitter_ankle_left", "jitter_ankle_right"}
    for metric, v in got.items():
        assert v["ratio"] <= (1.0 if metric.startswith("jitter") else 1.1), (metric, v)
