"""The calibration picture of a 3-sensor rig: no sensor under a legend, no label over another,
every sensor and its label inside its panel."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from kinfuse.calibrate.report import report_figure  # noqa: E402
from kinfuse.calibrate.result import CalibrationResult  # noqa: E402
from kinfuse.geometry import apply_transform  # noqa: E402
from kinfuse.io.extrinsics import Extrinsics  # noqa: E402
from kinfuse.record.sim import SimBackend  # noqa: E402
from kinfuse.skeleton import K4ABT32  # noqa: E402


def crowd_result() -> CalibrationResult:
    """The crowd scene's true rig (3 sensors around a 6 x 6 m room) in the world a floor
    calibration gives it (origin on the floor under sensor0, x its view on the floor): one
    sensor in a far corner of the top view, two at about one x and height in the side view;
    every sensor sees the room's floor and walls, a person stands in the middle."""
    true = SimBackend(scene="crowd", seconds=1, depth=False).extrinsics()
    T0 = true.pose(true.sensors[0])
    x = T0[:3, 2] * [1, 1, 0]
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross([0, 0, 1.0], x), [0, 0, 1.0]])
    to_ref = np.eye(4)
    to_ref[:3, :3], to_ref[:3, 3] = R, -R @ (T0[:3, 3] * [1, 1, 0])
    poses = {s: to_ref @ true.pose(s) for s in true.sensors}
    g = np.linspace(0, 6000, 25)
    xx, yy = np.meshgrid(g, g)
    floor = np.c_[xx.ravel(), yy.ravel(), np.zeros(xx.size)]
    wall = np.c_[xx.ravel(), np.full(xx.size, 6000.0), yy.ravel() * 0.45]
    room = apply_transform(to_ref, np.r_[floor, wall])
    clouds = {s: apply_transform(np.linalg.inv(T), room) for s, T in poses.items()}
    person = np.zeros((1, K4ABT32.n_joints, 3)) + apply_transform(to_ref, [[3000.0, 3000.0, 900.0]])
    person[0, :, 2] += np.linspace(0, 800, K4ABT32.n_joints)
    ext = Extrinsics(poses, {"frame": "floor", "up": "+z"}, {})
    return CalibrationResult(ext, true.sensors[0], "skeleton", clouds=clouds,
                             skeletons={s: person for s in poses})


def test_no_sensor_or_label_is_hidden():
    fig = report_figure(crowd_result())
    try:
        fig.canvas.draw()
        renderer = fig.canvas.get_renderer()
        for ax in fig.axes[:2]:  # the top and the side view
            legend = ax.get_legend().get_window_extent(renderer)
            frame = ax.get_window_extent(renderer)
            markers = [ln for ln in ax.get_lines() if ln.get_marker() == "s"]
            assert len(markers) == 3
            for ln in markers:
                x, y = ax.transData.transform(ln.get_xydata()[0])
                assert not legend.contains(x, y), f"{ax.get_title()}: a sensor under the legend"
                assert frame.contains(x, y)
            labels = [t for t in ax.texts if t.get_text().strip().startswith("sensor")]  # name, maybe figures
            assert sorted(t.get_text().split()[0] for t in labels) == ["sensor0", "sensor1", "sensor2"]
            boxes = [t.get_window_extent(renderer) for t in labels]
            for i in range(len(boxes)):
                assert frame.contains(boxes[i].x0, boxes[i].y0) and frame.contains(
                    boxes[i].x1, boxes[i].y1), f"{ax.get_title()}: {labels[i].get_text()} cut"
                for j in range(i):
                    assert not boxes[i].overlaps(boxes[j]), (
                        f"{ax.get_title()}: {labels[i].get_text()} over {labels[j].get_text()}")
    finally:
        plt.close(fig)
