"""`kinfuse surfaces fit`: the three methods on the simulator's calibration scenes, residuals,
and the fits the points do not determine."""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from kinfuse.cli.app import app
from kinfuse.errors import UsageError
from kinfuse.geometry import invert_transform
from kinfuse.record.sim import display as disp
from kinfuse.surfaces.fit import fit_point, fit_points
from kinfuse.surfaces.model import read_surfaces
from tests.support import write_body_streams


def _session(tmp_path, scene):
    from kinfuse.io.extrinsics import write_extrinsics
    from kinfuse.record.sim import simulate

    sim = simulate(scene, seed=1, depth=False)
    paths = write_body_streams(sim, tmp_path)
    write_extrinsics(tmp_path / "extrinsics.json", sim.extrinsics)
    return sim, paths


def _px_args():
    return [a for u, v in disp.CAL_PX for a in ("--px", f"{u:g},{v:g}")]


def _corner_error(path) -> np.ndarray:
    s = read_surfaces(path)["display"]
    return np.linalg.norm(s.rectangle() - disp.DISPLAY_CORNERS, axis=1)


def test_fit_by_touch(tmp_path):
    _, paths = _session(tmp_path, "display-touch")
    out = tmp_path / "surfaces.json"
    args = ["surfaces", "fit", "-e", str(tmp_path / "extrinsics.json"), "-o", str(out),
            "--pixels", "3840,2160", *_px_args()]
    for p in paths:
        args += ["--touch", str(p)]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    assert "residual" in res.output
    assert _corner_error(out).max() < 80  # fused fingertips are tens of mm off


def test_fit_by_pointing_and_its_refusals(tmp_path):
    from kinfuse.fuse import fuse_streams
    from kinfuse.io.fused import FusedReader

    _, paths = _session(tmp_path, "display-point")
    fused = tmp_path / "point.fused.jsonl"
    fuse_streams([str(p) for p in paths], tmp_path / "extrinsics.json", str(fused))
    out = tmp_path / "surfaces.json"
    res = CliRunner().invoke(app, ["surfaces", "fit", "-e", str(tmp_path / "extrinsics.json"),
                                   "-o", str(out), "--pixels", "3840,2160", "--size-mm",
                                   "2000,1125", "--point", str(fused), *_px_args()])
    assert res.exit_code == 0, res.output
    # a degree of aiming error from 2-3 m: each target ~50 mm off per ray
    assert _corner_error(out).max() < 300
    with FusedReader(fused) as r:
        frames, js = list(r), r.info.joint_set
    half = frames[: len(frames) // 2]  # the first place only
    with pytest.raises(UsageError, match="one place|multiple of"):
        fit_point("display", half, js, disp.CAL_PX, disp.DISPLAY_PIXELS)


def test_fit_by_corners_in_a_sensor_frame(tmp_path):
    sim, _ = _session(tmp_path, "display-touch")
    T = invert_transform(sim.extrinsics.sensor_to_world["sensor1"])  # world -> sensor1
    corners = (disp.DISPLAY_CORNERS @ T[:3, :3].T + T[:3, 3]).round(1).tolist()
    f = tmp_path / "corners.yaml"
    f.write_text(yaml.safe_dump({"frame": "sensor1", "surfaces": {"display": {
        "corners": corners, "pixels": [3840, 2160]}}}))
    out = tmp_path / "surfaces.json"
    res = CliRunner().invoke(app, ["surfaces", "fit", "--corners", str(f), "-e",
                                   str(tmp_path / "extrinsics.json"), "-o", str(out)])
    assert res.exit_code == 0, res.output
    assert _corner_error(out).max() < 1.0
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"frame": "sensor9", "surfaces": {"display": {
        "corners": corners, "pixels": [3840, 2160]}}}))
    res = CliRunner().invoke(app, ["surfaces", "fit", "--corners", str(bad), "-e",
                                   str(tmp_path / "extrinsics.json"), "-o", str(out)])
    assert res.exit_code == 2 and "sensor9" in res.output


def test_points_that_do_not_determine_a_rectangle_are_refused():
    X = disp.DISPLAY_CORNERS
    px = np.array(disp.CAL_PX)
    fit = fit_points("d", [disp.display_point(p) for p in px], px, disp.DISPLAY_PIXELS)
    assert max(fit.residuals_mm) < 1e-6
    assert np.allclose(fit.surface.rectangle(), X, atol=1e-6)  # exact points: exact rectangle
    line = [(0, 0), (1000, 500), (2000, 1000)]
    with pytest.raises(UsageError, match="one line"):
        fit_points("d", [disp.display_point(p) for p in line], line, disp.DISPLAY_PIXELS)
    with pytest.raises(UsageError, match="3 or more"):
        fit_points("d", X[:2], px[:2], disp.DISPLAY_PIXELS)


def test_pointing_offset_fit_and_correction_round_trip(tmp_path):
    """Rays off their targets by a constant pitch and yaw: the fit finds both, the correction
    takes them off, and the surfaces file carries them to fuse."""
    from kinfuse.surfaces.model import fit_rectangle, read_pointing_offset, write_surfaces
    from kinfuse.surfaces.offset import correct, fit_offset, surfaces_up

    surf = fit_rectangle("display", disp.DISPLAY_CORNERS, list(disp.DISPLAY_PIXELS))
    up = surfaces_up({"display": surf})
    assert np.allclose(up, [0, 0, 1])  # from the display's own rows, not a world axis
    rng = np.random.default_rng(3)
    origins = rng.uniform([2000, 2500, 1500], [4000, 4000, 1700], (12, 3))
    targets = np.array([disp.display_point(p) for p in rng.uniform([0, 0], [3840, 2160], (12, 2))])
    true = (targets - origins) / np.linalg.norm(targets - origins, axis=1, keepdims=True)
    off = correct(true, up, -1.5, 2.0)  # correct() with minus the offset puts it on
    pitch, yaw = fit_offset(origins, off, targets, up)
    assert pitch == pytest.approx(1.5, abs=0.05) and yaw == pytest.approx(-2.0, abs=0.05)
    assert np.allclose(correct(off, up, pitch, yaw), true, atol=2e-3)
    write_surfaces(tmp_path / "s.json", {"display": surf}, (pitch, yaw))
    assert read_pointing_offset(tmp_path / "s.json") == pytest.approx((pitch, yaw), abs=1e-3)
    assert read_surfaces(tmp_path / "s.json")["display"].width_mm == pytest.approx(2000)
