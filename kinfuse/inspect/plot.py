"""Top view of a rig: sensors with their fields of view, body trajectories per sensor or person."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from kinfuse.errors import UsageError
from kinfuse.geometry import apply_transform
from kinfuse.io import detect_kind, stream_sensors

NFOV_HALF_ANGLE_DEG = 37.5  # NFOV unbinned: 75 x 65 degrees
NFOV_RANGE_MM = 3860.0


def _plane_axes(world: dict) -> tuple[int, int, str, str]:
    """Which two coordinates make a top view: x-y for a z-up floor frame, x-z for a camera frame."""
    if str(world.get("up", "")).lstrip("+") == "z" or world.get("frame") == "floor":
        return 0, 1, "x (mm)", "y (mm)"
    return 0, 2, "x (mm)", "z (mm)"


def plot_top_view(paths, out_png, progress=None) -> Path:
    """Draw every input into one top view; returns the PNG path written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from kinfuse.inspect.summary import summarize_stream

    files = [Path(p) for p in paths]
    files = [f for p in files for f in (sorted(p.rglob("*")) if p.is_dir() else [p]) if f.is_file()]
    kinds = {}
    for f in files:
        try:
            kinds[f] = detect_kind(f)
        except Exception:  # noqa: BLE001 - a directory may hold unrelated files; skip them
            continue
    ext = None
    for f, k in kinds.items():
        if k == "extrinsics":
            from kinfuse.io.extrinsics import read_extrinsics

            ext = read_extrinsics(f)
            break
    a, b, xlabel, ylabel = _plane_axes(ext.world if ext else {})
    fig, ax = plt.subplots(figsize=(8, 8))
    colours = plt.get_cmap("tab10")
    drawn = 0
    if ext:
        for i, s in enumerate(ext.sensors):
            T = ext.pose(s)
            pos, view = T[:3, 3], T[:3, 2]
            heading = np.arctan2(view[b], view[a])
            half = np.radians(NFOV_HALF_ANGLE_DEG)
            arc = heading + np.linspace(-half, half, 20)
            wedge = np.vstack([[pos[a], pos[b]],
                               np.c_[pos[a] + NFOV_RANGE_MM * np.cos(arc), pos[b] + NFOV_RANGE_MM * np.sin(arc)],
                               [pos[a], pos[b]]])
            ax.fill(wedge[:, 0], wedge[:, 1], color=colours(i % 10), alpha=0.08)
            ax.plot(pos[a], pos[b], marker="s", ms=10, color=colours(i % 10))
            ax.annotate(s, (pos[a], pos[b]), textcoords="offset points", xytext=(6, 6))
            drawn += 1
    stream_kinds = ("bodies_jsonl", "k4abt_json", "ntu", "mcap")
    sensor_index = {s: i for i, s in enumerate(ext.sensors)} if ext else {}
    for f, k in kinds.items():
        if k in stream_kinds:
            for sensor in stream_sensors(f) if k == "mcap" else [None]:
                s = summarize_stream(f, sensor=sensor, keep_trajectories=True)
                xyz, _ = s["_pelvis"]
                if not len(xyz):
                    continue
                name = s["sensor"]
                if ext and name in ext.sensor_to_world and s["frame"] != "world":
                    xyz = apply_transform(ext.pose(name), xyz)
                colour = colours(sensor_index.setdefault(name, len(sensor_index)) % 10)
                ax.plot(xyz[:, a], xyz[:, b], ".", ms=1.5, color=colour, alpha=0.5,
                        label=f"{name} pelvis")
                drawn += 1
        elif k == "fused_jsonl":
            drawn += _plot_fused(ax, f, a, b)
    if not drawn:
        plt.close(fig)
        raise UsageError("nothing to plot: give body streams, fused output or extrinsics")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.set_title("kinfuse: top view")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper right", fontsize=8, markerscale=6)
    from kinfuse.io.output import Output

    out = Path(out_png)
    try:
        with Output(out) as f:
            fig.savefig(f, format="png", dpi=110, bbox_inches="tight")
    finally:
        plt.close(fig)
    return out


def _plot_fused(ax, path, a, b) -> int:
    import matplotlib.pyplot as plt
    import orjson

    tracks: dict[int, list] = {}
    with open(path, "rb") as f:
        f.readline()
        for line in f:
            rec = orjson.loads(line)
            for body in rec["bodies"]:
                tracks.setdefault(body["id"], []).append(body["joint_positions"][0])
    colours = plt.get_cmap("tab20")
    for i, (pid, pts) in enumerate(sorted(tracks.items())):
        p = np.asarray(pts)
        ax.plot(p[:, a], p[:, b], "-", lw=1, color=colours(i % 20), label=f"person {pid}")
    return len(tracks)
