"""Top view of a rig: sensors with their fields of view, body trajectories per sensor or person.

Drawn in the house style (kinfuse/plotstyle.py): metres, one colour per sensor, people in
colours no sensor uses, gaps in a track left as gaps, a legend.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kinfuse import plotstyle as style
from kinfuse.errors import FormatError, UsageError
from kinfuse.geometry import apply_transform
from kinfuse.io import detect_kind, stream_sensors

NFOV_HALF_ANGLE_DEG = 37.5  # NFOV unbinned: 75 x 65 degrees
NFOV_RANGE_MM = 3860.0
STREAM_KINDS = ("bodies_jsonl", "k4abt_json", "ntu", "mcap")
PLOTTABLE = (*STREAM_KINDS, "fused", "extrinsics")


_AXES = "xyz"


@dataclass
class View:
    """How 3-D world points become the picture's 2-D: `basis` (2, 3) rows are the picture's x
    and y axes, `about` says where up came from (for the title)."""

    basis: np.ndarray
    xlabel: str
    ylabel: str
    about: str


def stated_up(world: dict | None) -> np.ndarray | None:
    """The up vector a world description states ("up": "+z", "z", "-y"...), or None."""
    text = str((world or {}).get("up") or "").strip().lower()
    if not text or text[-1] not in _AXES:
        return None
    up = np.zeros(3)
    up[_AXES.index(text[-1])] = -1.0 if text.startswith("-") else 1.0
    return up


def _axis_view(up: np.ndarray, about: str) -> View:
    """Looking down `up` snapped to its nearest world axis: the other two axes, ordered so that
    (picture x, picture y, up) is right-handed (for +z: x right, y up the page)."""
    a, b = _pair(up)
    basis = np.zeros((2, 3))
    basis[0, a] = basis[1, b] = 1.0
    return View(basis, _AXES[a], _AXES[b], about)


def _pair(up: np.ndarray) -> tuple[int, int]:
    k = int(np.argmax(np.abs(up)))
    a, b = (k + 1) % 3, (k + 2) % 3  # e_a x e_b = e_k
    return (a, b) if up[k] > 0 else (b, a)


def _levelled_view(up: np.ndarray, about: str) -> View:
    """Looking down an up that is no world axis (a tilted camera's frame): the picture's x is
    the nearest axis's first partner made horizontal, its y completes a right-handed frame."""
    a, _ = _pair(up)
    x = np.eye(3)[a] - up * up[a]
    x /= np.linalg.norm(x)
    y = np.cross(up, x)
    b = int(np.argmax(np.abs(y)))
    return View(np.stack([x, y]), f"{_AXES[a]}, levelled", f"{_AXES[b]}, levelled", about)


SNAP_DEG = 5.0  # an estimated up this close to an axis is that axis (spines scatter by more)


def choose_view(world: dict | None, spine: np.ndarray | None, source: str) -> View:
    """The top view: down the world's stated up; else down the people's mean spine direction
    (an axis when it is within SNAP_DEG of one, else levelled); else, with neither, the x-y
    plane, titled as what it is."""
    up = stated_up(world)
    if up is not None:
        k = int(np.argmax(np.abs(up)))
        return _axis_view(up, f"up {'+' if up[k] > 0 else '-'}{_AXES[k]}, from {source}'s world")
    if spine is not None and np.linalg.norm(spine) > 0:
        u = spine / np.linalg.norm(spine)
        k = int(np.argmax(np.abs(u)))
        off = float(np.degrees(np.arccos(min(1.0, abs(u[k])))))
        name = ("+" if u[k] > 0 else "-") + _AXES[k]
        about = (f"up from the people's mean spine, {off:.0f} deg from {name}; {source} "
                 "states no up")
        return _axis_view(u, about) if off <= SNAP_DEG else _levelled_view(u, about)
    return View(np.eye(3)[:2], "x", "y", f"x-y plane: {source} states no up and shows no people")


def plot_inputs(paths) -> dict[Path, str]:
    """The inputs --plot can draw (file -> kind: a stream kind, "fused" or "extrinsics"),
    session directories expanded like `inspect` does; raises UsageError, before anything is
    read, when there is nothing to draw."""
    from kinfuse.inspect.summary import session_tree_files

    kinds: dict[Path, str] = {}
    for p in map(Path, paths):
        if not p.is_dir():
            kind = _plot_kind(p)  # a file given by name must be readable: FormatError says why
            if kind in PLOTTABLE:
                kinds[p] = kind
            continue
        for f in session_tree_files(p):
            try:
                kind = _plot_kind(f)
            except FormatError:
                continue  # a directory may hold files that are not ours: not something to draw
            if kind in PLOTTABLE:
                kinds[f] = kind
    if not kinds:
        names = ", ".join(str(p) for p in paths)
        raise UsageError(f"nothing to plot in {names}: --plot draws body streams, fused output and "
                         "extrinsics (an MKV alone has neither poses nor bodies)")
    return kinds


def _plot_kind(p: Path) -> str:
    kind = detect_kind(p)
    if kind == "fused_jsonl":
        return "fused"
    if kind == "mcap":
        from kinfuse.inspect.summary import _is_fused_mcap

        return "fused" if _is_fused_mcap(p) else kind
    return kind


def plot_top_view(paths, out_png, progress=None, notes: list | None = None) -> Path:
    """Draw every input into one top view; returns the PNG path written. `notes` (a list)
    gets what the caller should tell the user about what was drawn (where the poses came from)."""
    import matplotlib.pyplot as plt

    from kinfuse.io.output import Output

    fig = top_view_figure(paths, notes)
    out = Path(out_png)
    try:
        with Output(out) as f:
            fig.savefig(f, format="png", dpi=110, bbox_inches="tight")
    finally:
        plt.close(fig)
    return out


def _choose_extrinsics(kinds: dict, paths, notes):
    """The extrinsics to draw: one given by name before one found in a directory; a found one
    is said (a session's truth/extrinsics.json is the simulator's ground truth)."""
    given = {Path(p) for p in paths if not Path(p).is_dir()}
    files = [f for f, k in kinds.items() if k == "extrinsics"]
    chosen = next((f for f in files if f in given), files[0] if files else None)
    if chosen is not None and chosen not in given and notes is not None:
        truth = chosen.parent.name == "truth"
        notes.append(f"sensor poses drawn from {chosen}" + (
            ": the simulator's ground truth, not a calibration (give an extrinsics file to "
            "draw that instead)" if truth else ", found in the session directory"))
    return chosen


def top_view_figure(paths, notes: list | None = None):
    """The top view as a matplotlib Figure (the caller closes it)."""
    import textwrap

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from kinfuse.inspect.summary import summarize_stream

    kinds = plot_inputs(paths)
    ext_file = _choose_extrinsics(kinds, paths, notes)
    poses: dict[str, np.ndarray] = {}
    world, source = None, None
    if ext_file is not None:
        from kinfuse.io.extrinsics import read_extrinsics

        ext = read_extrinsics(ext_file)
        poses = {s: ext.pose(s) for s in ext.sensors}
        world, source = ext.world, ext_file.name
    fused = [(f, *_read_fused(f)) for f, k in kinds.items() if k == "fused"]
    if world is None and fused:  # a fused file knows its world and poses: its header's
        f, header, _, _ = fused[0]
        world = header.get("world") if isinstance(header.get("world"), dict) else {}
        source, poses = f.name, _header_poses(f, header)
    trails = []  # (sensor, xyz_mm) per stream
    spine = sum((sp for *_, sp in fused), np.zeros(3))
    for f, k in kinds.items():
        if k in STREAM_KINDS:
            for sensor in stream_sensors(f) if k == "mcap" else [None]:
                s = summarize_stream(f, sensor=sensor, keep_trajectories=True)
                xyz, _ = s["_pelvis"]
                if not len(xyz):
                    continue
                name, sp = s["sensor"], s["_spine"]
                if name in poses and s["frame"] != "world":
                    xyz = apply_transform(poses[name], xyz)
                    sp = poses[name][:3, :3] @ sp
                elif source is None:
                    source = f"{name}'s {s['frame']} frame"
                spine = spine + sp
                trails.append((name, xyz))
    view = choose_view(world, spine, source or "the input")
    B = view.basis
    colours = style.sensor_colours([*poses, *(n for n, _ in trails)])
    fig, ax = plt.subplots(figsize=(8, 8))
    drawn = 0
    for s, T in poses.items():
        pos, look = B @ style.to_m(T[:3, 3]), B @ T[:3, 2]
        heading = np.arctan2(look[1], look[0])
        half = np.radians(NFOV_HALF_ANGLE_DEG)
        arc = heading + np.linspace(-half, half, 20)
        reach = style.to_m(NFOV_RANGE_MM)
        wedge = np.vstack([pos, np.c_[pos[0] + reach * np.cos(arc), pos[1] + reach * np.sin(arc)],
                           pos])
        ax.fill(wedge[:, 0], wedge[:, 1], color=colours[s], alpha=0.08)
        ax.plot(pos[0], pos[1], marker=style.SENSOR_MARKER, ms=10, color=colours[s], ls="",
                mec="black", label=f"{s} (field of view)")
        ax.annotate(s, (pos[0], pos[1]), textcoords="offset points", xytext=(6, 6))
        drawn += 1
    for name, xyz in trails:
        w = style.to_m(xyz) @ B.T
        ax.plot(w[:, 0], w[:, 1], ".", ms=1.5, color=colours[name], alpha=0.5,
                label=f"{name}: pelvis of its bodies")
        drawn += 1
    for _, _, tracks, _ in fused:
        drawn += _draw_tracks(ax, tracks, B)
    if not drawn:
        plt.close(fig)
        raise UsageError("nothing to plot: the inputs hold no sensors and no bodies")
    style.style_axes(ax, view.xlabel, view.ylabel)
    ax.set_title(textwrap.fill(f"kinfuse: top view ({view.about})", 90), fontsize=9)
    style.legend(ax)
    return fig


def _header_poses(path, header: dict) -> dict[str, np.ndarray]:
    """A fused header's sensor_to_world per sensor, checked as an extrinsics file's are."""
    from kinfuse.geometry import is_rigid
    from kinfuse.io.extrinsics import MAX_TRANSLATION_MM
    from kinfuse.io.values import as_array, as_dict

    where = "header sensor_to_world"
    raw = header.get("sensor_to_world")
    if raw is None:
        return {}
    poses = {}
    for s, T in as_dict(raw, str(path), where, "sensor_to_world").items():
        T = as_array(T, (4, 4), str(path), f"{where}.{s}", "sensor_to_world")
        if not (np.isfinite(T).all() and is_rigid(T)
                and np.abs(T[:3, 3]).max() <= MAX_TRANSLATION_MM):
            raise FormatError(str(path), f"{where}.{s}", "not a rigid transform within 100 km")
        poses[s] = T
    return poses


def _read_fused(path):
    """A fused file's header, its people's pelvis tracks {id: (t_usec, xyz_mm)} and the sum of
    their spine directions."""
    from kinfuse.inspect.summary import neck_index, spine_sum
    from kinfuse.io.fused import FusedReader

    tracks: dict[int, tuple[list, list]] = {}
    spine = np.zeros(3)
    with FusedReader(path) as reader:  # checked: a damaged fused file is one line, exit 2
        js = reader.info.joint_set
        pelvis, neck = js.pelvis_index, neck_index(js)
        for frame in reader:
            if not frame.n_people:
                continue
            spine += spine_sum(frame.positions_mm, frame.confidence, pelvis, neck)
            for pid, joints in zip(frame.ids.tolist(), frame.positions_mm[:, pelvis], strict=True):
                t, pts = tracks.setdefault(pid, ([], []))
                t.append(frame.timestamp_usec)
                pts.append(joints)
        header = dict(reader.info.header)
    return header, tracks, spine


def _draw_tracks(ax, tracks, B) -> int:
    for i, (pid, (t, pts)) in enumerate(sorted(tracks.items())):
        p = style.break_gaps(t, style.to_m(pts) @ B.T)
        ax.plot(p[:, 0], p[:, 1], "-", lw=1, color=style.person_colour(i), label=f"person {pid}")
    return len(tracks)
