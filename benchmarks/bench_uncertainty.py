"""Calibration uncertainty that bounds the error (issue 20): on simulated sessions with ground
truth, every calibration's true error of each sensor's pose (relative to the reference) against
what it states in extrinsics.json, `sigma_trans_mm` / `sigma_rot_deg` (the RMS of the norm of the
position error, of the rotation angle error; docs/extrinsics.md).

The stated bound is 2 sigma + 2 mm (2 sigma + 0.05 deg). Targets over the table (method x scene
x seed): the error within the bound in >= 98% of the calibrations, and median(error / sigma) >=
0.4 (sigma not inflated). Also: every method on sample_data within its bound.

Every scene 20 s, depth scenes at 1 depth frame/s. `make bench` (quick): seed 1 of the
two-sensor rigs (QUICK_CASES); full: seeds 1-3 of CASES and sample_data.
"""

from __future__ import annotations

import time

import numpy as np

from benchmarks.bench_calibrate import _inputs
from benchmarks.run import quick_size, simulated
from kinfuse.calibrate import calibrate
from kinfuse.errors import CalibrationError
from kinfuse.geometry import invert_transform, transform_error

BOUND_K, BOUND_MM, BOUND_DEG = 2.0, 2.0, 0.05
# scene, depth, methods, seconds: the exercise rig is the real recordings' (2 sensors ~45 deg
# apart at 2.3-2.9 m); paper and room4 have calibration objects, walk has almost none
CASES = (
    ("paper", True, ("skeleton", "planes", "icp"), 20.0),
    ("walk", True, ("skeleton", "planes", "icp"), 20.0),
    ("exercise", True, ("skeleton", "planes", "icp"), 20.0),
    ("room4", True, ("skeleton", "planes"), 20.0),
    ("standing", False, ("skeleton", "skeleton-average"), 20.0),
    ("stepback", False, ("skeleton", "skeleton-average"), 20.0),
    ("exercise2", False, ("skeleton",), 20.0),
)
SAMPLE_METHODS = ("skeleton", "skeleton-average", "icp", "planes")


def sensor_errors(result, truth) -> list[dict]:
    """Per non-reference sensor: true and stated error of its pose relative to the reference."""
    ref = result.reference
    ext = result.extrinsics
    out = []
    for s in result.sensors:
        if s == ref:
            continue
        est = invert_transform(ext.pose(ref)) @ ext.pose(s)
        rot, trans = transform_error(est, invert_transform(truth.pose(ref)) @ truth.pose(s))
        d = ext.diagnostics.get(s, {})
        out.append({"sensor": s, "err_deg": rot, "err_mm": trans,
                    "sigma_deg": d.get("sigma_rot_deg", np.nan),
                    "sigma_mm": d.get("sigma_trans_mm", np.nan)})
    return out


def within(r: dict) -> bool:
    return (r["err_mm"] <= BOUND_K * r["sigma_mm"] + BOUND_MM
            and r["err_deg"] <= BOUND_K * r["sigma_deg"] + BOUND_DEG)


def table(seeds, quick: bool, cases=CASES, progress=None) -> list[dict]:
    recs = []
    for scene, depth, methods, seconds in cases:
        for seed in seeds:
            opts = {"seconds": seconds, "depth": depth}
            if depth:
                opts["depth_fps"] = quick_size("bench_uncertainty", "depth_fps", 1.0)
            sim = simulated(scene, seed=seed, **opts)
            inputs = _inputs(sim, depth=depth)
            for method in methods:
                t0 = time.perf_counter()
                try:
                    res = calibrate(inputs, method=method, world="sensor")
                except CalibrationError as e:
                    recs.append({"scene": scene, "seed": seed, "method": method,
                                 "refused": str(e)})
                    continue
                for r in sensor_errors(res, sim.extrinsics):
                    r.update(scene=scene, seed=seed, method=method,
                             seconds=time.perf_counter() - t0,
                             warned=any("disagree" in w for w in res.warnings))
                    recs.append(r)
                    if progress:
                        progress(r)
    return recs


def sample_data(methods=SAMPLE_METHODS) -> list[dict]:
    from pathlib import Path

    from kinfuse.io.extrinsics import read_extrinsics

    root = Path(__file__).resolve().parents[1] / "sample_data"
    truth = read_extrinsics(root / "truth" / "extrinsics.json")
    out = []
    for m in methods:
        res = calibrate([root], method=m)
        for r in sensor_errors(res, truth):
            r["method"] = m
            out.append(r)
    return out


def _row(name, value, unit, target=None, ok=None, note=None, digits=3):
    row = {"name": name, "value": round(float(value), digits), "unit": unit}
    if target is not None:
        row.update(target=target, ok=bool(ok))
    if note:
        row["note"] = note
    return row


def summary_rows(recs: list[dict], samples: list[dict]) -> list[dict]:
    done = [r for r in recs if "refused" not in r]
    refused = [r for r in recs if "refused" in r]
    ok = np.array([within(r) for r in done])
    rt = np.array([r["err_mm"] / r["sigma_mm"] for r in done])
    rr = np.array([r["err_deg"] / r["sigma_deg"] for r in done])
    rows = [
        _row("calibrations (method x scene x seed x sensor) in the table", len(done), "count",
             digits=0, note=f"refused: {len(refused)} "
             + "; ".join(f"{r['method']} {r['scene']} seed {r['seed']}" for r in refused)),
        _row("true error within 2 sigma + 2 mm / 0.05 deg", ok.mean(), "fraction", ">= 0.98",
             ok.mean() >= 0.98),
        _row("median true error / sigma, translation", np.median(rt), "x", ">= 0.4",
             np.median(rt) >= 0.4),
        _row("median true error / sigma, rotation", np.median(rr), "x", ">= 0.4",
             np.median(rr) >= 0.4),
        _row("worst true error / bound, translation",
             max(r["err_mm"] / (BOUND_K * r["sigma_mm"] + BOUND_MM) for r in done), "x"),
        _row("worst true error / bound, rotation",
             max(r["err_deg"] / (BOUND_K * r["sigma_deg"] + BOUND_DEG) for r in done), "x"),
    ]
    for m in sorted({r["method"] for r in done}):
        sub = [r for r in done if r["method"] == m]
        rows.append(_row(
            f"{m}: within the bound / median error over sigma (mm)",
            np.mean([within(r) for r in sub]), "fraction",
            note=f"{m}: " + "; ".join(
                f"{r['scene']}/{r['seed']}/{r['sensor']} {r['err_mm']:.1f}/{r['sigma_mm']:.1f} mm "
                f"{r['err_deg']:.3f}/{r['sigma_deg']:.3f} deg" for r in sub)
            + f"; median err/sigma {np.median([r['err_mm'] / r['sigma_mm'] for r in sub]):.2f} mm, "
            f"{np.median([r['err_deg'] / r['sigma_deg'] for r in sub]):.2f} deg"))
    for r in samples:
        rows.append(_row(f"sample_data, {r['method']}: translation error / bound",
                         r["err_mm"] / (BOUND_K * r["sigma_mm"] + BOUND_MM), "x", "<= 1",
                         within(r), note=f"sample_data {r['method']}: {r['err_mm']:.1f} mm "
                         f"(sigma {r['sigma_mm']:.1f}), {r['err_deg']:.3f} deg "
                         f"(sigma {r['sigma_deg']:.3f})", digits=2))
    return rows


QUICK_CASES = (  # the quick run's share: the two-sensor rigs, ICP on the paper's only
    ("paper", True, ("skeleton", "planes", "icp"), 20.0),
    ("walk", True, ("skeleton", "planes"), 20.0),
    ("exercise", True, ("skeleton", "planes"), 20.0),
    ("standing", False, ("skeleton", "skeleton-average"), 20.0),
    ("stepback", False, ("skeleton",), 20.0),
)


def run(quick: bool = False) -> list[dict]:
    if quick:  # sample_data's methods are pinned by tests/test_calibrate_uncertainty.py
        return summary_rows(table([1], quick, QUICK_CASES), [])
    return summary_rows(table([1, 2, 3], quick), sample_data())
