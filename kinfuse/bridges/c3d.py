"""C3D (biomechanics' binary marker format) through ezc3d: every person in one file.

Points are labelled `<id>:<JOINT>` (e.g. `3:WRIST_LEFT`; ezc3d spills labels past 255 into
POINT:LABELS2 as the format says), one point per person and joint, in the grid's order; frame 0
is the first fused frame, POINT:RATE the grid's rate, POINT:UNITS mm, the fused world's axes.
A person absent from a frame is an invalid point there (residual -1, coordinates NaN), the
format's own way of saying "not seen", so a person entering late, leaving early or coming back
is one set of labels with gaps. Residuals carry the fused confidence, recoded as residual =
4 - level (HIGH 1, MEDIUM 2, LOW 3, NONE 4): smaller is better, as for a residual, and the level
can be read back exactly. kinfuse knows no reconstruction error in mm per point, so the residual
is no error estimate. The KINFUSE parameter group keeps the joint set and the master-clock time
of frame 0 (text: C3D's integers are 16-bit).
"""

from __future__ import annotations

import numpy as np

from kinfuse.bridges.atomic import atomic_path
from kinfuse.bridges.tracks import Grid
from kinfuse.errors import DependencyError


def residual_of(confidence: np.ndarray) -> np.ndarray:
    return 4.0 - confidence.astype(np.float64)


def write_c3d(grid: Grid, path: str) -> int:
    """All people of the grid to a C3D at `path` (atomically); returns the points written."""
    try:
        import ezc3d
    except ImportError:
        raise DependencyError("C3D export needs ezc3d: pip install 'kinfuse[bridges]'") from None
    names = grid.joint_set.joint_names
    J, K = len(names), grid.n_ticks
    people = list(grid.people.values())
    labels = [f"{p.id}:{n}" for p in people for n in names]
    points = np.full((4, len(labels), K), np.nan)
    points[3] = 1.0
    residuals = np.full((1, len(labels), K), -1.0)
    for i, p in enumerate(people):
        cols = slice(i * J, (i + 1) * J)
        points[:3, cols][:, :, p.ticks] = p.positions_mm.transpose(2, 1, 0)
        residuals[0, cols][:, p.ticks] = residual_of(p.confidence).T
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [float(grid.rate_hz)]
    c["parameters"]["POINT"]["LABELS"]["value"] = tuple(labels)
    c["parameters"]["POINT"]["DESCRIPTIONS"]["value"] = tuple(
        f"person {p.id} {n}" for p in people for n in names)
    c["data"]["points"] = points
    c["data"]["meta_points"] = {"residuals": residuals}
    c.add_parameter("POINT", "UNITS", "mm")
    c.add_parameter("KINFUSE", "JOINT_SET", grid.joint_set.name)
    c.add_parameter("KINFUSE", "FIRST_TIME_USEC", str(int(grid.times_usec[0])))
    c.add_parameter("KINFUSE", "FRAME", "world")
    with atomic_path(path, suffix=".c3d") as tmp:
        c.write(tmp)
    return len(labels)
