"""`inspect --plot` of fused output: fused MCAP draws like fused JSONL; without extrinsics the
top view looks down the file's own world's up (its header), or the people's spines where that
world states none, and the title says which; a session's ground-truth poses are named."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import orjson  # noqa: E402
import pytest  # noqa: E402
from typer.testing import CliRunner  # noqa: E402

from kinfuse.cli.app import app  # noqa: E402
from kinfuse.inspect.plot import top_view_figure  # noqa: E402
from kinfuse.io.extrinsics import read_extrinsics  # noqa: E402

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data"
STREAMS = sorted(SAMPLE.glob("*.bodies.jsonl"))
TRUTH = SAMPLE / "truth" / "extrinsics.json"


def invoke(*args):
    result = CliRunner().invoke(app, [str(a) for a in args], env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    return result


@pytest.fixture(scope="module")
def fused(tmp_path_factory):
    """sample_data fused with the true (floor, z up) extrinsics, to JSONL and to MCAP; and with
    extrinsics in the reference sensor's frame (`--world sensor`: no up stated)."""
    d = tmp_path_factory.mktemp("fused")
    sensor_world = d / "sensor_world.json"
    invoke("calibrate", *STREAMS, "-o", sensor_world, "--method", "skeleton", "--world", "sensor")
    for name, ext in (("f.jsonl", TRUTH), ("f.mcap", TRUTH), ("s.jsonl", sensor_world)):
        invoke("-q", "fuse", *STREAMS, "-e", ext, "-o", d / name)
    return d


def people(fig) -> dict[str, np.ndarray]:
    ax = fig.axes[0]
    return {ln.get_label(): ln.get_xydata() for ln in ax.get_lines()
            if ln.get_label().startswith("person")}


def sensors(fig) -> dict[str, np.ndarray]:
    return {ln.get_label().split()[0]: ln.get_xydata()[0] for ln in fig.axes[0].get_lines()
            if ln.get_label().endswith("(field of view)")}


def test_fused_mcap_plots_like_fused_jsonl(fused, tmp_path):
    png = tmp_path / "p.png"
    result = invoke("inspect", fused / "f.mcap", "--plot", png)
    assert png.stat().st_size > 10_000 and f"wrote {png}" in result.output
    a, b = top_view_figure([fused / "f.mcap"]), top_view_figure([fused / "f.jsonl"])
    try:
        pa, pb = people(a), people(b)
        assert pa.keys() == pb.keys() and len(pa) == 2
        for k in pa:
            np.testing.assert_allclose(pa[k], pb[k], atol=1e-6, equal_nan=True)
    finally:
        plt.close(a)
        plt.close(b)


def test_without_extrinsics_the_view_is_down_the_files_up(fused):
    """The fused header says up +z (floor world): x against y, not against height, and the
    sensors where the header's poses put them."""
    fig = top_view_figure([fused / "f.jsonl"])
    try:
        ax = fig.axes[0]
        assert (ax.get_xlabel(), ax.get_ylabel()) == ("x (m)", "y (m)")
        assert "up +z" in ax.get_title() and "f.jsonl" in ax.get_title()
        ext = read_extrinsics(TRUTH)
        got = sensors(fig)
        assert set(got) == set(ext.sensors)
        for s, xy in got.items():
            np.testing.assert_allclose(xy, ext.pose(s)[:2, 3] / 1000.0, atol=1e-3)
    finally:
        plt.close(fig)


def test_a_world_without_up_is_levelled_by_the_peoples_spines(fused):
    """`--world sensor` (a tilted camera's frame, no up): the picture is the floor plan seen
    from above all the same, as the distances between the plotted points show."""
    floor, tilted = top_view_figure([fused / "f.jsonl"]), top_view_figure([fused / "s.jsonl"])
    try:
        assert "people's mean spine" in tilted.axes[0].get_title()
        assert "states no up" in tilted.axes[0].get_title()
        a = np.concatenate([p[~np.isnan(p).any(1)] for p in people(floor).values()])
        b = np.concatenate([p[~np.isnan(p).any(1)] for p in people(tilted).values()])
        assert len(a) == len(b) > 500
        rng = np.random.default_rng(0)
        i, j = rng.integers(0, len(a), (2, 2000))
        da = np.linalg.norm(a[i] - a[j], axis=1)
        db = np.linalg.norm(b[i] - b[j], axis=1)
        # the same plan up to a rotation: distances agree (calibration and spines: a few cm);
        # x against height (the old view) would be off by metres
        assert np.median(np.abs(da - db)) < 0.05 and np.percentile(np.abs(da - db), 95) < 0.15
    finally:
        plt.close(floor)
        plt.close(tilted)


def test_a_sessions_ground_truth_poses_are_named_and_a_given_file_wins(tmp_path):
    png = tmp_path / "p.png"
    result = invoke("inspect", SAMPLE, "--plot", png)
    assert "truth/extrinsics.json: the simulator's ground truth" in result.output
    # an extrinsics file given by name is the one drawn, and nothing is said about truth/
    moved = orjson.loads(TRUTH.read_bytes())
    for s in moved["sensors"].values():
        s["sensor_to_world"][0][3] += 1000.0
    own = tmp_path / "mine.json"
    own.write_bytes(orjson.dumps(moved))
    fig = top_view_figure([SAMPLE, own])
    try:
        ext = read_extrinsics(own)
        for s, xy in sensors(fig).items():
            np.testing.assert_allclose(xy, ext.pose(s)[:2, 3] / 1000.0, atol=1e-3)
    finally:
        plt.close(fig)
    result = invoke("inspect", SAMPLE, own, "--plot", png)
    assert "ground truth" not in result.output


def test_a_damaged_pose_in_a_fused_header_is_one_line(fused, tmp_path):
    lines = (fused / "f.jsonl").read_bytes().splitlines()
    header = orjson.loads(lines[0])
    header["sensor_to_world"]["sensor1"][0][0] = 7.0  # not a rotation
    bad = tmp_path / "bad.jsonl"
    bad.write_bytes(b"\n".join([orjson.dumps(header), *lines[1:]]) + b"\n")
    result = CliRunner().invoke(app, ["inspect", str(bad), "--plot", str(tmp_path / "p.png")])
    assert result.exit_code == 2
    assert "header sensor_to_world.sensor1" in result.output and "Traceback" not in result.output
