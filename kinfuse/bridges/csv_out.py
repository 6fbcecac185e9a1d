"""CSV of fused people: long (one row per frame, person and joint) or wide (per frame and person).

Long: `time_usec,id,joint,x_mm,y_mm,z_mm,confidence` (joint by its k4abt name), the layout
pandas, R and spreadsheets pivot as they like. Wide: `time_usec,id,` then per joint
`<JOINT>_x_mm,<JOINT>_y_mm,<JOINT>_z_mm,<JOINT>_confidence`. Rows by time, then id, then joint
(k4abt order); a person absent from a frame has no rows there (a gap is rows left out). Positions
in world mm to 0.1 mm, as in fused JSONL; time_usec is the fused master clock.
"""

from __future__ import annotations

import numpy as np

from kinfuse.bridges.tracks import Grid
from kinfuse.io.output import Output

LONG_HEADER = "time_usec,id,joint,x_mm,y_mm,z_mm,confidence"


def _rows(grid: Grid):
    """Every person-tick, in output order: (tick, id, positions (J, 3), confidence (J,))."""
    ticks, ids, pos, conf = [], [], [], []
    for p in grid.people.values():
        ticks.append(p.ticks)
        ids.append(np.full(len(p.ticks), p.id, np.int64))
        pos.append(p.positions_mm)
        conf.append(p.confidence)
    ticks, ids = np.concatenate(ticks), np.concatenate(ids)
    order = np.lexsort((ids, ticks))
    return (ticks[order], ids[order], np.concatenate(pos)[order], np.concatenate(conf)[order])


def write_csv(grid: Grid, path: str, wide: bool = False) -> int:
    """Write the grid's people as CSV to `path` (atomically); returns the data rows written."""
    ticks, ids, pos, conf = _rows(grid)
    names = grid.joint_set.joint_names
    times = grid.times_usec[ticks].tolist()
    pos = np.round(pos, 1)
    written = 0
    with Output(path) as f:
        if wide:
            cols = [f"{n}_{c}" for n in names for c in ("x_mm", "y_mm", "z_mm", "confidence")]
            f.write(("time_usec,id," + ",".join(cols) + "\n").encode())
            row_format = "%d,%d," + ",".join(["%.1f,%.1f,%.1f,%d"] * len(names)) + "\n"
            for t, pid, p, c in zip(times, ids.tolist(), pos, conf, strict=True):
                values = np.column_stack([p, c]).ravel().tolist()
                f.write((row_format % (t, pid, *values)).encode())
                written += 1
            return written
        f.write((LONG_HEADER + "\n").encode())
        for t, pid, p, c in zip(times, ids.tolist(), pos.tolist(), conf.tolist(), strict=True):
            lead = f"{t},{pid},"
            f.write("".join(f"{lead}{n},{x:.1f},{y:.1f},{z:.1f},{k}\n"
                            for n, (x, y, z), k in zip(names, p, c, strict=True)).encode())
            written += len(names)
    return written
