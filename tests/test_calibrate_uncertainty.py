"""calibrate: stated uncertainty that bounds the true error (sample_data's truth), per method;
the halves' agreement scales an over-confident fit; a depth method that disagrees with the
skeletons beyond both stated uncertainties is warned about."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from kinfuse.calibrate import calibrate
from kinfuse.calibrate.estimate import PairEstimate
from kinfuse.calibrate.uncertainty import held_out_inflation, methods_apart
from kinfuse.geometry import invert_transform, make_transform, move_information, transform_error
from kinfuse.io.extrinsics import read_extrinsics

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data"


@pytest.mark.parametrize("method", ["skeleton", "skeleton-average", "icp", "planes"])
def test_every_method_states_a_bound_that_holds_on_sample_data(method, tmp_path):
    out = tmp_path / "e.json"
    res = calibrate([SAMPLE], method=method, output=out)
    truth = read_extrinsics(SAMPLE / "truth" / "extrinsics.json")
    ext = read_extrinsics(out)  # the fields as written and read back
    d = ext.diagnostics["sensor1"]
    est = invert_transform(ext.pose("sensor0")) @ ext.pose("sensor1")
    rot, trans = transform_error(est, invert_transform(truth.pose("sensor0"))
                                 @ truth.pose("sensor1"))
    assert trans <= 2 * d["sigma_trans_mm"] + 2.0, (method, trans, d["sigma_trans_mm"])
    assert rot <= 2 * d["sigma_rot_deg"] + 0.05, (method, rot, d["sigma_rot_deg"])
    # and sigma is of the size of the error, not a blanket: within 20x of the skeletons' error
    assert d["sigma_trans_mm"] < 20 * max(trans, 5.0)
    if method in ("icp", "planes"):
        assert "skeleton_apart_mm" in d
    assert res.extrinsics.diagnostics["sensor1"]["sigma_trans_mm"] == d["sigma_trans_mm"]


def _estimate(sigma_rot_deg, sigma_mm, halves_deg, halves_mm):
    pivot = np.array([100.0, -200.0, 2500.0])
    info_c = np.diag([np.radians(sigma_rot_deg) ** -2] * 3 + [sigma_mm**-2] * 3)
    e = PairEstimate("b", "a", make_transform(np.eye(3), [1500.0, 0, 300.0]), "skeleton",
                     information=move_information(info_c, pivot))
    e.info.update(halves_rot_deg=halves_deg, halves_trans_mm=halves_mm,
                  pivot_mm=pivot.tolist())
    return e


def _rms(e):
    from kinfuse.calibrate.uncertainty import _origin_sigmas
    from kinfuse.geometry import skew

    pivot = np.asarray(e.info["pivot_mm"])
    M = np.eye(6)
    M[3:, :3] = skew(pivot)
    rot, pos = _origin_sigmas(M.T @ e.information @ M, pivot, e.T[:3, 3])
    return np.degrees(rot), pos


def test_halves_that_disagree_more_than_the_fit_says_scale_its_uncertainty_up():
    agree = _estimate(0.05, 5.0, 0.05, 8.0)  # halves as far apart as 5 mm / axis allows
    before = _rms(agree)
    assert held_out_inflation(agree) == (1.0, 1.0)
    assert _rms(agree) == pytest.approx(before)
    apart = _estimate(0.05, 5.0, 0.05, 60.0)  # 60 mm apart: 5 mm was too confident
    f_rot, f_trans = held_out_inflation(apart)
    assert f_rot == 1.0 and f_trans > 10
    rot, pos = _rms(apart)
    assert pos == pytest.approx(60.0 / np.sqrt(2), rel=1e-3)  # E|a - b|^2 = 2 sigma^2
    assert rot == pytest.approx(before[0], rel=1e-6)  # the rotation is left as it was
    turned = _estimate(0.05, 5.0, 0.5, 8.0)
    f_rot, _ = held_out_inflation(turned)
    assert f_rot > 10 and _rms(turned)[0] == pytest.approx(0.5 / np.sqrt(2), rel=1e-3)


def test_methods_that_disagree_beyond_their_uncertainties_are_warned_about():
    from kinfuse.calibrate.graph import GraphSolution

    T = make_transform(np.eye(3), [2000.0, 0, 0])
    sig = {"b": {"rot_deg": 0.1, "trans_mm": 20.0}}
    skel = GraphSolution("a", {"a": np.eye(4), "b": T}, sigmas=sig)
    near = GraphSolution("a", {"a": np.eye(4), "b": make_transform(np.eye(3), [2030.0, 0, 0])},
                         sigmas={"b": {"rot_deg": 0.05, "trans_mm": 5.0}})
    apart, notes = methods_apart(skel, near, "planes")
    assert notes == [] and apart["b"]["skeleton_apart_mm"] == pytest.approx(30.0)
    # 30 mm from a skeleton that states 20: the refinement's 5 mm is raised to what the
    # distance shows, sqrt(30^2 - 20^2)
    assert near.sigmas["b"]["trans_mm"] == pytest.approx(np.sqrt(30.0**2 - 20.0**2))
    assert near.sigmas["b"]["rot_deg"] == 0.05
    far = GraphSolution("a", {"a": np.eye(4), "b": make_transform(np.eye(3), [2060.0, 0, 0])},
                        sigmas={"b": {"rot_deg": 0.05, "trans_mm": 5.0}})
    _, notes = methods_apart(skel, far, "planes")
    assert len(notes) == 1 and "disagree" in notes[0] and "\n" not in notes[0]


def test_a_fit_without_joint_orientations_says_so(tmp_path, caplog):
    # a fallback that used to be silent: streams that carry no orientations (identity
    # quaternions) leave the rotation to the body shapes; the log and extrinsics.json say it
    import logging

    from test_calibrate_synth import make_session, write_streams

    session, _ = make_session(seconds=10, seed=5)
    session = {k: (t, pos, np.tile([1.0, 0, 0, 0], q.shape[:-1] + (1,)), conf)
               for k, (t, pos, q, conf) in session.items()}
    out = tmp_path / "e.json"
    with caplog.at_level(logging.INFO, logger="kinfuse.calibrate"):
        calibrate(write_streams(tmp_path, session), method="skeleton", output=out)
    assert "joint orientations not used (the streams carry none)" in caplog.text
    d = read_extrinsics(out).diagnostics
    sensor = next(s for s, v in d.items() if v.get("method") == "skeleton")
    assert d[sensor]["orientations_used"] is False
