"""The calibration picture (the paper's Figure 2, plus what the refinement changed).

Rows, in the house style (kinfuse/plotstyle.py: metres, one colour per sensor, legends):
1. the rig after calibration, top and side views: every sensor's points, a few of the reference
   person's skeletons (few, so that the strokes stay readable), the sensors and where they look,
   each with the bound its position error is stated to stay within (a dashed circle, 2 sigma
   + 2 mm magnified BOUND_SCALE times, and the figures), so that methods that claim different
   accuracies do not look equally good;
2. with a refinement (ICP): a zoom on the overlap, before (the skeleton start) and after, in the
   same window, so that the shift is visible at the scale it happened;
3. the residual: per sensor, the distance from its overlap points to the nearest point any other
   sensor saw, before and after, as histograms with the medians and the pose change in numbers.

Reads only what the calibration result carries (`extrinsics`, `clouds`, `start_poses`,
`skeletons`, `method`, `reference`), each defensively: a result without clouds or start poses
gets row 1 alone.
"""

from __future__ import annotations

import numpy as np

from kinfuse import plotstyle as style
from kinfuse.geometry import apply_transform

MAX_POINTS = 15000  # per sensor and panel: enough to judge alignment, quick to draw
MAX_KD_POINTS = 60000  # per sensor, for the nearest-neighbour residual
OVERLAP_MM = 60.0  # a point closer than this to another sensor's points is in the overlap
ZOOM_HALF_M = 0.6  # half the side of the overlap zoom
SKELETONS_DRAWN = 3  # instants of the reference person drawn in row 1
PAIR_MM = 300.0  # two sensors' skeleton samples this close (pelvis) show the same instant
FLOOR_CLEARANCE_MM = 150.0  # above the floor: objects and people, what the zoom is about
BOUND_SCALE = 10.0  # the stated bound's circle, magnified: 50 mm is a dot at room scale


def _subsample(points: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    if len(points) <= n:
        return points
    return points[np.random.default_rng(seed).choice(len(points), n, replace=False)]


def _cloud_points(result, sensor) -> np.ndarray | None:
    cloud = (getattr(result, "clouds", None) or {}).get(sensor)
    pts = getattr(cloud, "points", cloud)
    if pts is None or not len(pts):
        return None
    return np.asarray(pts, dtype=float)


def _world_clouds(result, poses, limit) -> dict[str, np.ndarray]:
    out = {}
    for k, s in enumerate(result.sensors):
        pts = _cloud_points(result, s)
        if pts is not None and s in poses:
            out[s] = apply_transform(np.asarray(poses[s], float), _subsample(pts, limit, k))
    return out


def residuals(result, poses) -> dict[str, np.ndarray]:
    """Per sensor, the distance (mm) from each of its points to the nearest point of every other
    sensor's cloud, with all sensors at `poses`."""
    from scipy.spatial import cKDTree

    clouds = _world_clouds(result, poses, MAX_KD_POINTS)
    out = {}
    for s, pts in clouds.items():
        others = [c for o, c in clouds.items() if o != s]
        if others:
            out[s] = cKDTree(np.vstack(others)).query(pts, k=1)[0]
    return out


def _pose_change(a, b) -> tuple[float, float]:
    """Rotation (deg) and translation (mm) between two poses of one sensor."""
    from kinfuse.geometry import rotation_angle_deg

    a, b = np.asarray(a, float), np.asarray(b, float)
    return (float(rotation_angle_deg(a[:3, :3].T @ b[:3, :3])),
            float(np.linalg.norm(a[:3, 3] - b[:3, 3])))


LABEL_CLEARANCE_M = 0.6  # sensor labels closer than this in a view are stacked


def _stated_bound(result, sensor) -> tuple[float, float] | None:
    """(deg, mm): the bound a sensor's pose error is stated to stay within (2 sigma + 0.05 deg,
    2 sigma + 2 mm; calibrate/uncertainty.py), or None for the reference."""
    from kinfuse.calibrate.uncertainty import BOUND_DEG, BOUND_MM, bound

    d = result.extrinsics.diagnostics.get(sensor, {})
    if "sigma_trans_mm" not in d:
        return None
    return bound(d["sigma_rot_deg"], BOUND_DEG), bound(d["sigma_trans_mm"], BOUND_MM)


def _draw_rig(ax, result, poses, view, colours, bones, window=None, skeletons=True) -> None:
    from matplotlib.patches import Circle

    a, b = (0, 1) if view == "top" else (0, 2)
    placed: list[np.ndarray] = []  # label anchors so far: a label near another goes below it
    for k, s in enumerate(result.sensors):
        colour = colours[s]
        T = np.asarray(poses[s], float)
        pts = _cloud_points(result, s)
        if pts is not None:
            w = style.to_m(apply_transform(T, _subsample(pts, MAX_POINTS, k)))
            if window is not None:
                (x0, x1), (y0, y1) = window
                keep = (w[:, a] >= x0) & (w[:, a] <= x1) & (w[:, b] >= y0) & (w[:, b] <= y1)
                if result.extrinsics.world.get("frame") == "floor":  # what stands on it
                    keep &= w[:, 2] > style.to_m(FLOOR_CLEARANCE_MM)
                w = w[keep]
            ax.scatter(w[:, a], w[:, b], s=0.6 if window is not None else 0.3, c=colour,
                       alpha=0.5, linewidths=0, rasterized=True, label=f"{s} points")
        skel = _shared_skeletons(result, poses, s)
        if skeletons and skel is not None:
            from matplotlib.collections import LineCollection

            w = style.to_m(skel)
            segs = np.concatenate([f[bones][:, :, [a, b]] for f in w])  # (n * B, 2, 2), one per bone
            ax.add_collection(LineCollection(segs, colors=colour, linewidths=1.0, alpha=0.9,
                                             label=f"{s} skeleton"))
        if window is None:
            c = style.to_m(T[:3, 3])
            view_dir = T[:3, 2]
            ax.plot(c[a], c[b], marker=style.SENSOR_MARKER, color=colour, ms=8, mec="black", ls="")
            ax.annotate("", xy=(c[a] + 0.6 * view_dir[a], c[b] + 0.6 * view_dir[b]),
                        xytext=(c[a], c[b]),
                        arrowprops={"arrowstyle": "->", "color": colour, "lw": 1.5})
            here = np.array([c[a], c[b]])
            near = sum(np.linalg.norm(here - p) < LABEL_CLEARANCE_M for p in placed)
            placed.append(here)
            label = s
            bnd = _stated_bound(result, s)
            if bnd is not None:  # the stated bound of its position, drawn to scale
                ax.add_patch(Circle((c[a], c[b]), style.to_m(bnd[1]) * BOUND_SCALE, fill=False,
                                    ls="--", lw=1.0, ec=colour))
                label += f" \u00b1{bnd[1]:.0f} mm / {bnd[0]:.2f} deg"
            # beside the marker, away from where it looks (the arrow); the k-th of sensors
            # within LABEL_CLEARANCE_M of each other a line lower, so that no label covers one
            side = -1.0 if view_dir[a] > 0 else 1.0
            ax.annotate(label, (c[a], c[b]), textcoords="offset points", color=colour,
                        fontsize=8, xytext=(8 * side, 4 - 11 * near),
                        ha="left" if side > 0 else "right", va="bottom")
    style.style_axes(ax, "x", "y" if view == "top" else "z")
    if window is not None:
        ax.set_xlim(*window[0])
        ax.set_ylim(*window[1])
        ax.set_aspect("equal", adjustable="box")
    else:
        ax.margins(0.15)  # the sensors' markers and their labels (outwards) inside the frame
    # below the axes, never over a sensor or the points (a rig fills its picture's corners)
    style.legend(ax, loc="upper center", bbox_to_anchor=(0.5, -0.11), ncol=3)


def _shared_skeletons(result, poses, sensor) -> np.ndarray | None:
    """A few of `sensor`'s skeleton samples in the world (mm), preferring the instants another
    sensor's sample lies near (pelvis within 0.3 m), so that the strokes drawn are pairs lying
    on top of each other, not a tangle of people at different instants."""
    samples = getattr(result, "skeletons", None) or {}
    if samples.get(sensor) is None or not len(samples[sensor]) or sensor not in poses:
        return None
    world = {s: apply_transform(np.asarray(poses[s], float), np.asarray(v, float))
             for s, v in samples.items() if s in poses and v is not None and len(v)}
    mine = world[sensor]
    others = [v[:, 0] for s, v in world.items() if s != sensor]
    idx = np.arange(len(mine))
    if others:
        d = np.linalg.norm(mine[:, None, 0] - np.vstack(others)[None], axis=-1).min(axis=1)
        if (d < PAIR_MM).any():
            idx = idx[d < PAIR_MM]
    pick = idx[np.linspace(0, len(idx) - 1, min(SKELETONS_DRAWN, len(idx))).round().astype(int)]
    return mine[pick]


def _overlap_window(result, poses, after: dict) -> tuple | None:
    """A top-view square around the middle of the points that overlap after refinement, the
    floor left out when the world has one (floor points overlap everywhere and show nothing)."""
    clouds = _world_clouds(result, poses, MAX_KD_POINTS)
    floor = result.extrinsics.world.get("frame") == "floor"
    near = []
    for s, d in after.items():
        if s in clouds:
            keep = (d < OVERLAP_MM) & ((clouds[s][:, 2] > FLOOR_CLEARANCE_MM) if floor else True)
            near.append(clouds[s][keep])
    near = [n for n in near if len(n)]
    if not near:
        return None
    centre = style.to_m(np.median(np.vstack(near), axis=0))
    return ((centre[0] - ZOOM_HALF_M, centre[0] + ZOOM_HALF_M),
            (centre[1] - ZOOM_HALF_M, centre[1] + ZOOM_HALF_M))


def refinement_figures(result) -> dict[str, dict]:
    """Per refined sensor: the pose change and the overlap residual before and after (mm)."""
    start = getattr(result, "start_poses", None) or {}
    final = result.extrinsics.sensor_to_world
    if not start or not getattr(result, "clouds", None):
        return {}
    before, after = residuals(result, start), residuals(result, final)
    out = {}
    for s in result.sensors:
        if s not in before or s not in after or s not in start:
            continue
        overlap = (before[s] < OVERLAP_MM) | (after[s] < OVERLAP_MM)
        rot, trans = _pose_change(start[s], final[s])
        out[s] = {"moved_deg": rot, "moved_mm": trans, "overlap_points": int(overlap.sum()),
                  "median_before_mm": float(np.median(before[s][overlap])) if overlap.any() else None,
                  "median_after_mm": float(np.median(after[s][overlap])) if overlap.any() else None,
                  "_before": before[s][overlap], "_after": after[s][overlap]}
    return out


def draw_report(result, path) -> None:
    """Write the picture as a PNG (see the module docstring for what it shows)."""
    import matplotlib.pyplot as plt

    from kinfuse.io.output import Output

    fig = report_figure(result)
    with Output(path) as f:
        fig.savefig(f, format="png", dpi=110)
    plt.close(fig)


def report_figure(result):
    """The picture as a matplotlib Figure (the caller closes it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from kinfuse.skeleton import JOINT_SETS, K4ABT32

    skeletons = getattr(result, "skeletons", None) or {}
    n_j = next((np.asarray(s).shape[1] for s in skeletons.values()), K4ABT32.n_joints)
    js = next((j for j in JOINT_SETS.values() if j.n_joints == n_j), K4ABT32)
    bones = np.asarray(js.bones)
    final = result.extrinsics.sensor_to_world
    start = getattr(result, "start_poses", None) or {}
    colours = style.sensor_colours(result.sensors)
    figures = refinement_figures(result)
    rows = 3 if figures else 1
    fig, axes = plt.subplots(rows, 2, figsize=(12, 5.4 * rows), squeeze=False)
    for c, view in enumerate(("top", "side")):
        _draw_rig(axes[0, c], result, final, view, colours, bones)
        axes[0, c].set_title(f"after {result.method}: {view} view", fontsize=10)
    if figures:
        window = _overlap_window(result, final, residuals(result, final))
        for c, (title, poses) in enumerate((("skeleton start", start), (f"after {result.method}", final))):
            ax = axes[1, c]
            poses = {s: poses.get(s, final[s]) for s in result.sensors}
            if window is None:
                ax.set_axis_off()
                continue
            _draw_rig(ax, result, poses, "top", colours, bones, window=window, skeletons=False)
            ax.set_title(f"overlap zoom ({2 * ZOOM_HALF_M:.1f} m square), {title}", fontsize=10)
        ax = axes[2, 0]
        top = max(float(np.percentile(np.r_[f["_before"], f["_after"]], 98)) for f in figures.values()
                  if len(f["_before"]))
        bins = np.linspace(0, max(top, 1.0), 40)
        for s, f in figures.items():
            if not len(f["_before"]):
                continue
            ax.hist(f["_before"], bins=bins, histtype="step", ls="--", color=colours[s],
                    label=f"{s} before: median {f['median_before_mm']:.1f} mm")
            ax.hist(f["_after"], bins=bins, histtype="stepfilled", alpha=0.35, color=colours[s],
                    label=f"{s} after: median {f['median_after_mm']:.1f} mm")
        ax.set_xlabel("distance to the nearest point another sensor saw (mm)")
        ax.set_ylabel("overlap points")
        ax.set_title("residual in the overlap, before and after", fontsize=10)
        ax.grid(True, lw=0.3, alpha=0.5)
        style.legend(ax)
        ax = axes[2, 1]
        ax.set_axis_off()
        lines = [f"what {result.method} changed (start: the skeleton calibration)", ""]
        for s, f in figures.items():
            lines.append(f"{s}: moved {f['moved_deg']:.2f} deg / {f['moved_mm']:.1f} mm")
            bnd = _stated_bound(result, s)
            if bnd is not None:
                lines.append(f"   stated error within {bnd[1]:.0f} mm / {bnd[0]:.2f} deg")
            if f["median_before_mm"] is not None:
                lines.append(f"   overlap residual median {f['median_before_mm']:.1f} -> "
                             f"{f['median_after_mm']:.1f} mm over {f['overlap_points']} points")
        ax.text(0.0, 1.0, "\n".join(lines), va="top", ha="left", family="monospace", fontsize=9,
                transform=ax.transAxes)
    worst = max((d.get("residual_rms_mm") or 0 for d in result.extrinsics.diagnostics.values()),
                default=0)
    bounds = [b for b in (_stated_bound(result, s) for s in result.sensors) if b is not None]
    claim = (f"\nposition error stated within {max(b[1] for b in bounds):.0f} mm, rotation "
             f"{max(b[0] for b in bounds):.2f} deg (2 sigma + 2 mm / 0.05 deg; dashed circles: "
             f"that bound x{BOUND_SCALE:g})" if bounds else "")
    fig.suptitle(f"kinfuse calibrate: {len(result.sensors)} sensors, reference "
                 f"{result.reference}, method {result.method}, worst skeleton residual "
                 f"{worst:.0f} mm{claim}", fontsize=11)
    fig.tight_layout(rect=(0, 0, 1, 0.97 if bounds else 0.98))
    return fig
