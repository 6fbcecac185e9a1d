"""The calibration picture (the paper's Figure 2): each sensor's points and skeletons in the world,
coloured per sensor, top and side views, before and after the ICP refinement."""

from __future__ import annotations

import numpy as np

from kinfuse.geometry import apply_transform

MAX_POINTS = 15000  # per sensor and panel: enough to judge alignment, quick to draw
COLORS = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf", "#8c564b", "#e377c2"]


def _subsample(points: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    if len(points) <= n:
        return points
    return points[np.random.default_rng(seed).choice(len(points), n, replace=False)]


def _draw(ax, result, poses, view: str, bones) -> None:
    a, b = (0, 1) if view == "top" else (0, 2)
    for k, s in enumerate(result.sensors):
        color = COLORS[k % len(COLORS)]
        T = poses[s]
        cloud = result.clouds.get(s)
        if cloud is not None and len(cloud.points):
            pts = _subsample(cloud.points, MAX_POINTS, k)
            w = apply_transform(T, pts.astype(float)) / 1000.0
            ax.scatter(w[:, a], w[:, b], s=0.3, c=color, alpha=0.35, linewidths=0, rasterized=True)
        skel = result.skeletons.get(s)
        if skel is not None:
            w = apply_transform(T, skel) / 1000.0
            for frame in w:
                seg = frame[bones]  # (B, 2, 3)
                ax.plot(seg[:, :, a].T, seg[:, :, b].T, color=color, lw=0.8, alpha=0.9)
        c = T[:3, 3] / 1000.0
        view_dir = T[:3, 2]
        ax.plot(c[a], c[b], marker="^" if view == "top" else "s", color=color, ms=8, mec="black")
        ax.annotate("", xy=(c[a] + 0.6 * view_dir[a], c[b] + 0.6 * view_dir[b]), xytext=(c[a], c[b]),
                    arrowprops={"arrowstyle": "->", "color": color, "lw": 1.5})
        ax.text(c[a], c[b], f"  {s}", color=color, fontsize=8, va="bottom")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)" if view == "top" else "z (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, lw=0.3, alpha=0.5)


def draw_report(result, path) -> None:
    """Write the picture as a PNG: rows before/after refinement (one row without ICP)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from kinfuse.io.base import AtomicOutput
    from kinfuse.skeleton import JOINT_SETS, K4ABT32

    n_j = next((s.shape[1] for s in result.skeletons.values()), K4ABT32.n_joints)
    js = next((j for j in JOINT_SETS.values() if j.n_joints == n_j), K4ABT32)
    bones = js.bones
    final = result.extrinsics.sensor_to_world
    rows = [("skeleton start", result.start_poses), (f"after {result.method}", final)] \
        if result.clouds and result.start_poses else [(result.method, final)]
    fig, axes = plt.subplots(len(rows), 2, figsize=(12, 5.2 * len(rows)), squeeze=False)
    for r, (title, poses) in enumerate(rows):
        for c, view in enumerate(("top", "side")):
            _draw(axes[r, c], result, poses, view, bones)
            axes[r, c].set_title(f"{title}: {view} view", fontsize=10)
    worst = max((d.get("residual_rms_mm") or 0 for d in result.extrinsics.diagnostics.values()),
                default=0)
    fig.suptitle(f"kinfuse calibrate: {len(result.sensors)} sensors, reference "
                 f"{result.reference}, method {result.method}, worst skeleton residual "
                 f"{worst:.0f} mm", fontsize=11)
    fig.tight_layout()
    with AtomicOutput(path) as f:
        fig.savefig(f, format="png", dpi=110)
    plt.close(fig)
