"""Top view of a rig: sensors with their fields of view, body trajectories per sensor or person.

Drawn in the house style (kinfuse/plotstyle.py): metres, one colour per sensor, people in
colours no sensor uses, gaps in a track left as gaps, a legend.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from kinfuse import plotstyle as style
from kinfuse.errors import FormatError, UsageError
from kinfuse.geometry import apply_transform
from kinfuse.io import detect_kind, stream_sensors

NFOV_HALF_ANGLE_DEG = 37.5  # NFOV unbinned: 75 x 65 degrees
NFOV_RANGE_MM = 3860.0
STREAM_KINDS = ("bodies_jsonl", "k4abt_json", "ntu", "mcap")
PLOTTABLE = (*STREAM_KINDS, "fused_jsonl", "extrinsics")


def _plane_axes(world: dict) -> tuple[int, int, str, str]:
    """Which two coordinates make a top view: x-y for a z-up floor frame, x-z for a camera frame."""
    if str(world.get("up", "")).lstrip("+") == "z" or world.get("frame") == "floor":
        return 0, 1, "x", "y"
    return 0, 2, "x", "z"


def plot_inputs(paths) -> dict[Path, str]:
    """The inputs --plot can draw (file -> kind), session directories expanded like `inspect`
    does; raises UsageError, before anything is read, when there is nothing to draw."""
    from kinfuse.inspect.summary import inspectable

    kinds: dict[Path, str] = {}
    for p in map(Path, paths):
        if not p.is_dir():
            kind = detect_kind(p)  # a file given by name must be readable: FormatError says why
            if kind in PLOTTABLE:
                kinds[p] = kind
            continue
        for f in sorted(f for f in p.rglob("*") if f.is_file() and inspectable(f)):
            try:
                kind = detect_kind(f)
            except FormatError:
                continue  # a directory may hold files that are not ours: not something to draw
            if kind in PLOTTABLE:
                kinds[f] = kind
    if not kinds:
        names = ", ".join(str(p) for p in paths)
        raise UsageError(f"nothing to plot in {names}: --plot draws body streams, fused output and "
                         "extrinsics (an MKV alone has neither poses nor bodies)")
    return kinds


def plot_top_view(paths, out_png, progress=None) -> Path:
    """Draw every input into one top view; returns the PNG path written."""
    import matplotlib.pyplot as plt

    from kinfuse.io.output import Output

    fig = top_view_figure(paths)
    out = Path(out_png)
    try:
        with Output(out) as f:
            fig.savefig(f, format="png", dpi=110, bbox_inches="tight")
    finally:
        plt.close(fig)
    return out


def top_view_figure(paths):
    """The top view as a matplotlib Figure (the caller closes it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from kinfuse.inspect.summary import summarize_stream

    kinds = plot_inputs(paths)
    ext = None
    for f, k in kinds.items():
        if k == "extrinsics":
            from kinfuse.io.extrinsics import read_extrinsics

            ext = read_extrinsics(f)
            break
    a, b, xlabel, ylabel = _plane_axes(ext.world if ext else {})
    trails = []  # (sensor, xyz_mm) per stream
    for f, k in kinds.items():
        if k in STREAM_KINDS:
            for sensor in stream_sensors(f) if k == "mcap" else [None]:
                s = summarize_stream(f, sensor=sensor, keep_trajectories=True)
                xyz, _ = s["_pelvis"]
                if not len(xyz):
                    continue
                name = s["sensor"]
                if ext and name in ext.sensor_to_world and s["frame"] != "world":
                    xyz = apply_transform(ext.pose(name), xyz)
                trails.append((name, xyz))
    colours = style.sensor_colours([*(ext.sensors if ext else []), *(n for n, _ in trails)])
    fig, ax = plt.subplots(figsize=(8, 8))
    drawn = 0
    if ext:
        for s in ext.sensors:
            T = ext.pose(s)
            pos, view = style.to_m(T[:3, 3]), T[:3, 2]
            heading = np.arctan2(view[b], view[a])
            half = np.radians(NFOV_HALF_ANGLE_DEG)
            arc = heading + np.linspace(-half, half, 20)
            reach = style.to_m(NFOV_RANGE_MM)
            wedge = np.vstack([[pos[a], pos[b]],
                               np.c_[pos[a] + reach * np.cos(arc), pos[b] + reach * np.sin(arc)],
                               [pos[a], pos[b]]])
            ax.fill(wedge[:, 0], wedge[:, 1], color=colours[s], alpha=0.08)
            ax.plot(pos[a], pos[b], marker=style.SENSOR_MARKER, ms=10, color=colours[s], ls="",
                    mec="black", label=f"{s} (field of view)")
            ax.annotate(s, (pos[a], pos[b]), textcoords="offset points", xytext=(6, 6))
            drawn += 1
    for name, xyz in trails:
        w = style.to_m(xyz)
        ax.plot(w[:, a], w[:, b], ".", ms=1.5, color=colours[name], alpha=0.5,
                label=f"{name}: pelvis of its bodies")
        drawn += 1
    for f, k in kinds.items():
        if k == "fused_jsonl":
            drawn += _plot_fused(ax, f, a, b)
    if not drawn:
        plt.close(fig)
        raise UsageError("nothing to plot: the inputs hold no sensors and no bodies")
    style.style_axes(ax, xlabel, ylabel)
    ax.set_title("kinfuse: top view")
    style.legend(ax)
    return fig


def _plot_fused(ax, path, a, b) -> int:
    from kinfuse.io.fused import FusedReader

    tracks: dict[int, tuple[list, list]] = {}
    with FusedReader(path) as reader:  # checked: a damaged fused file is one line, exit 2
        for frame in reader:
            for pid, joints in zip(frame.ids.tolist(), frame.positions_mm, strict=True):
                t, pts = tracks.setdefault(pid, ([], []))
                t.append(frame.timestamp_usec)
                pts.append(joints[0])
    for i, (pid, (t, pts)) in enumerate(sorted(tracks.items())):
        p = style.break_gaps(t, style.to_m(pts))
        ax.plot(p[:, a], p[:, b], "-", lw=1, color=style.person_colour(i), label=f"person {pid}")
    return len(tracks)
