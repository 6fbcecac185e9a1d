"""Every picture follows kinfuse/plotstyle.py: metres, one colour per sensor (the same in the top
view and in the calibration picture), people in colours no sensor uses, gaps drawn as gaps."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import orjson  # noqa: E402
from matplotlib.collections import LineCollection, PathCollection  # noqa: E402
from matplotlib.colors import to_rgb  # noqa: E402

from kinfuse import plotstyle as style  # noqa: E402
from kinfuse.io.extrinsics import read_extrinsics  # noqa: E402

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data"


def rgb(c) -> tuple:
    return tuple(np.round(to_rgb(c), 3))


def test_palettes_and_gaps():
    assert not {rgb(c) for c in style.SENSOR_COLOURS} & {rgb(c) for c in style.PERSON_COLOURS}
    assert len(set(style.PERSON_COLOURS)) >= 8  # the 8-person crowd: no colour twice
    assert style.sensor_colours(["b", "a"]) == style.sensor_colours(["a", "b", "a"])
    assert style.axis_label("x") == "x (m)" and style.to_m([1500.0])[0] == 1.5
    t = np.r_[np.arange(10), np.arange(40, 50)] * 33_333  # lost for a second
    p = style.break_gaps(t, np.arange(20.0)[:, None].repeat(3, 1))
    assert len(p) == 21 and np.isnan(p[10]).all() and not np.isnan(np.delete(p, 10, 0)).any()
    assert len(style.break_gaps(np.arange(20) * 33_333, np.zeros((20, 3)))) == 20


def _fused_with_a_gap(tmp_path) -> Path:
    """sample_data fused with the true extrinsics, and person 1 lost for 2 s in the middle."""
    from kinfuse.fuse import fuse_streams

    fused = tmp_path / "fused.jsonl"
    fuse_streams([str(p) for p in sorted(SAMPLE.glob("*.bodies.jsonl"))],
                 SAMPLE / "truth" / "extrinsics.json", str(fused))
    lines = fused.read_bytes().splitlines()
    out = [lines[0]]
    for line in lines[1:]:
        rec = orjson.loads(line)
        if 8_000_000 < rec["timestamp_usec"] < 10_000_000:
            rec["bodies"] = [b for b in rec["bodies"] if b["id"] != 1]
        out.append(orjson.dumps(rec))
    fused.write_bytes(b"\n".join(out) + b"\n")
    return fused


def test_top_view_in_metres_with_sensor_and_person_colours(tmp_path):
    from kinfuse.inspect.plot import top_view_figure

    ext = read_extrinsics(SAMPLE / "truth" / "extrinsics.json")
    fig = top_view_figure([_fused_with_a_gap(tmp_path), SAMPLE / "truth" / "extrinsics.json",
                           *sorted(SAMPLE.glob("*.bodies.jsonl"))])
    try:
        ax = fig.axes[0]
        assert (ax.get_xlabel(), ax.get_ylabel()) == ("x (m)", "y (m)")
        colours = style.sensor_colours(ext.sensors)
        people = {rgb(c) for c in style.PERSON_COLOURS}
        sensors_seen, person_lines = {}, []
        for line in ax.get_lines():
            label = line.get_label()
            if line.get_marker() == style.SENSOR_MARKER:
                sensors_seen[label.split()[0]] = (rgb(line.get_color()), line.get_xydata()[0])
            elif label.startswith("person"):
                person_lines.append(line)
            elif label.endswith("pelvis of its bodies"):
                assert rgb(line.get_color()) == rgb(colours[label.split(":")[0]])
        assert set(sensors_seen) == set(ext.sensors)
        for s, (colour, xy) in sensors_seen.items():
            assert colour == rgb(colours[s])
            np.testing.assert_allclose(xy, ext.pose(s)[:2, 3] / 1000.0)  # metres
        assert person_lines and all(rgb(p.get_color()) in people for p in person_lines)
        gapped = next(p for p in person_lines if p.get_label() == "person 1")
        assert np.isnan(gapped.get_xydata()).any()  # the 2 s without person 1: a gap
        assert {t.get_text() for t in ax.get_legend().get_texts()} >= {"person 1", "sensor0 (field of view)"}
    finally:
        plt.close(fig)


def test_calibration_picture_shows_the_refinement(tmp_path):
    from kinfuse.calibrate import calibrate
    from kinfuse.calibrate.report import refinement_figures, report_figure

    result = calibrate([SAMPLE], method="icp", report=tmp_path / "c.png", output=tmp_path / "e.json")
    assert (tmp_path / "c.png").stat().st_size > 10_000
    figures = refinement_figures(result)
    moved = [s for s, f in figures.items() if f["moved_mm"] > 0.5]
    assert moved  # ICP moved a sensor, and the overlap residual went down for it
    for s in moved:
        assert figures[s]["median_after_mm"] < figures[s]["median_before_mm"]
    fig = report_figure(result)
    try:
        colours = style.sensor_colours(result.sensors)
        rig, side, zoom_before, zoom_after, hist, text = fig.axes[:6]
        for ax in (rig, zoom_before, zoom_after):
            assert (ax.get_xlabel(), ax.get_ylabel()) == ("x (m)", "y (m)")
        assert side.get_ylabel() == "z (m)"
        assert zoom_before.get_xlim() == zoom_after.get_xlim()  # the same window before and after
        for ax in (rig, zoom_after):
            for c in ax.collections:
                label = c.get_label()
                if isinstance(c, (PathCollection, LineCollection)) and label.split()[0] in colours:
                    got = rgb(c.get_edgecolor()[0] if isinstance(c, LineCollection) else c.get_facecolor()[0])
                    assert got == rgb(colours[label.split()[0]]), label
        words = " ".join(t.get_text() for t in text.texts)
        for s in moved:
            f = figures[s]
            assert f"{f['median_before_mm']:.1f} -> {f['median_after_mm']:.1f} mm" in words
        # metres: the rig panel spans the room (a few m), not thousands
        assert max(abs(v) for v in rig.get_xlim()) < 20
    finally:
        plt.close(fig)
