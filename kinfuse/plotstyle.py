"""The one style every kinfuse picture follows (inspect --plot, calibrate --report).

- Units: metres on every axis (`to_m`, `axis_label`); the files stay in millimetres.
- One colour per sensor everywhere: `sensor_colours(names)` gives a sensor the same colour in
  every picture of the same rig (by its place among the rig's sorted sensor names).
- People in colours no sensor uses: `PERSON_COLOURS` and `SENSOR_COLOURS` are disjoint, so a
  trajectory is never mistaken for a sensor's points.
- Gaps in a track are drawn as gaps (`break_gaps`), not as straight jumps across them.
- Every picture has a legend (`legend`).

Lowest layer (imports nothing of kinfuse, and matplotlib only inside functions): both
`calibrate` and `inspect` use it.
"""

from __future__ import annotations

import numpy as np

UNIT = "m"
MM_PER_UNIT = 1000.0

# Sensors: strong, saturated hues (tab10's first eight). People: a disjoint set of hues picked
# to stay apart from those and from each other (no sensor colour is ever a person's).
SENSOR_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
                  "#7f7f7f")
PERSON_COLOURS = ("#17becf", "#bcbd22", "#000000", "#f0027f", "#386cb0", "#66a61e", "#e6ab02",
                  "#a6761d", "#7570b3", "#1b9e77", "#d95f02", "#666666")
SENSOR_MARKER = "s"  # a sensor's position
LEGEND_MARKER_SIZE = 6
GAP_MIN_USEC = 300_000  # never break a track for less than this (body tracking hiccups, 30 fps)


def to_m(values_mm) -> np.ndarray:
    """Millimetres (every kinfuse file) to the pictures' metres."""
    return np.asarray(values_mm, dtype=float) / MM_PER_UNIT


def axis_label(axis: str) -> str:
    return f"{axis} ({UNIT})"


def sensor_colours(names) -> dict[str, str]:
    """Sensor name -> colour, by place among the sorted names (the same rig, the same colours)."""
    ordered = sorted(dict.fromkeys(str(n) for n in names))
    return {n: SENSOR_COLOURS[i % len(SENSOR_COLOURS)] for i, n in enumerate(ordered)}


def person_colour(index: int) -> str:
    return PERSON_COLOURS[index % len(PERSON_COLOURS)]


def break_gaps(t_usec, points, min_gap_usec: int = GAP_MIN_USEC) -> np.ndarray:
    """`points` (N, D) with a NaN row inserted wherever the time between two samples is more
    than 3 frame periods (and at least `min_gap_usec`): matplotlib lifts the pen there, so a
    track that was lost and found again shows the gap instead of a straight jump across it."""
    t = np.asarray(t_usec, dtype=np.int64)
    p = np.asarray(points, dtype=float)
    if len(t) < 2:
        return p
    d = np.diff(t)
    period = float(np.median(d[d > 0])) if (d > 0).any() else 0.0
    cut = np.nonzero(d > max(3.0 * period, min_gap_usec))[0] + 1
    if not len(cut):
        return p
    return np.insert(p, cut, np.nan, axis=0)


def legend(ax, **kwargs) -> None:
    """The legend every picture carries (upper right, small, one marker per entry)."""
    handles, labels = ax.get_legend_handles_labels()
    if not handles:
        return
    unique = dict(zip(labels, handles, strict=True))
    leg = ax.legend(unique.values(), unique.keys(), loc=kwargs.pop("loc", "upper right"),
                    fontsize=kwargs.pop("fontsize", 8), framealpha=0.85, **kwargs)
    for h in getattr(leg, "legend_handles", None) or getattr(leg, "legendHandles", []):
        if hasattr(h, "set_markersize"):  # one marker size in the key, whatever the plot's
            h.set_markersize(LEGEND_MARKER_SIZE)
            h.set_alpha(1.0)


def style_axes(ax, horizontal: str = "x", vertical: str = "y") -> None:
    """Metre labels, equal aspect, a light grid."""
    ax.set_xlabel(axis_label(horizontal))
    ax.set_ylabel(axis_label(vertical))
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, lw=0.3, alpha=0.5)
