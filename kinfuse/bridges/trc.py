"""TRC marker files (OpenSim, Pose2Sim): one per person, markers named by k4abt joint.

The layout OpenSim's TRCFileAdapter reads (tab-separated): `PathFileType 4 (X/Y/Z) <name>`;
the header names line `DataRate CameraRate NumFrames NumMarkers Units OrigDataRate
OrigDataStartFrame OrigNumFrames` and its values; `Frame# Time <marker> <blank> <blank> ...`;
the coordinate labels `X1 Y1 Z1 X2 ...`; a blank line; then one row per frame. Time is seconds
since the person's first frame, Frame# counts from 1 there. Rows run at the grid's rate from the
person's first frame to their last; a frame in which they were not seen keeps its row with empty
coordinates, what OpenSim reads as missing markers (NaN) and fills or skips in IK. Every cell
of a row is followed by a tab, as in the files OpenSim writes. Units: mm,
the fused world's axes (z up after a floor calibration; OpenSim's models stand along y, so a
model is placed by rotating it, or the markers in OpenSim's "Transform" tools).
"""

from __future__ import annotations

import numpy as np

from kinfuse.bridges.tracks import Grid, Person
from kinfuse.io.output import Output


def trc_text(grid: Grid, person: Person, name: str) -> str:
    names = grid.joint_set.joint_names
    J = len(names)
    first, last = int(person.ticks[0]), int(person.ticks[-1])
    n = last - first + 1
    rate = f"{grid.rate_hz:.6g}"
    time_s = (grid.times_usec[first:last + 1] - grid.times_usec[first]) / 1e6
    values = np.full((n, J * 3), np.nan)
    values[person.ticks - first] = np.round(person.positions_mm, 3).reshape(-1, J * 3)
    lines = [
        f"PathFileType\t4\t(X/Y/Z)\t{name}",
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame"
        "\tOrigNumFrames",
        f"{rate}\t{rate}\t{n}\t{J}\tmm\t{rate}\t1\t{n}",
        "Frame#\tTime\t" + "\t".join(f"{m}\t\t" for m in names),
        "\t\t" + "\t".join(f"X{i}\tY{i}\tZ{i}" for i in range(1, J + 1)),
        "",
    ]
    gap = "\t" * (J * 3)
    for k in range(n):
        row = values[k]
        # every cell followed by a tab, as OpenSim's own writer does: its reader drops one
        # trailing empty field, so a row of a missing person keeps all its (empty) cells
        cells = gap if np.isnan(row[0]) else "".join(f"{v:.3f}\t" for v in row.tolist())
        lines.append(f"{k + 1}\t{time_s[k]:.6f}\t{cells}")
    return "\n".join(lines) + "\n"


def write_trc(grid: Grid, person: Person, path: str, name: str) -> int:
    """One person's TRC at `path` (atomically); returns the rows written."""
    text = trc_text(grid, person, name)
    with Output(path) as f:
        f.write(text.encode())
    return int(person.ticks[-1] - person.ticks[0] + 1)
