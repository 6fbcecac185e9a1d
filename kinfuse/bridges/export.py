"""`kinfuse export`: a fused file (JSONL or MCAP) to CSV, TRC, C3D or BVH.

OUT is a file for csv and c3d (everyone in one file) and a directory for trc and bvh (one
`person-<id>.trc` / `.bvh` per person). Every output is atomic (kinfuse.bridges.atomic): a
failed export leaves nothing under the final names.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

from kinfuse.bridges import tracks
from kinfuse.bridges.atomic import atomic_dir, check_dir_target, check_file_target
from kinfuse.errors import UsageError

FORMATS = ("csv", "trc", "c3d", "bvh")
PER_PERSON = ("trc", "bvh")


@dataclass
class ExportSummary:
    output: str
    format: str
    rate_hz: float
    frames: int  # grid frames (ticks)
    people: dict[int, int] = field(default_factory=dict)  # id -> frames the person is in
    files: list[str] = field(default_factory=list)
    rows: int = 0  # csv: data rows
    # bvh: per joint name, the forward-kinematics error over every person and frame (mm)
    fk_error_mm: dict[str, dict[str, float]] = field(default_factory=dict)


def check_output(fmt: str, output: str) -> None:
    """Refuse an output that cannot be written before anything is read (UsageError)."""
    if fmt not in FORMATS:
        raise UsageError(f"--to must be one of {', '.join(FORMATS)}, got {fmt!r}")
    if fmt in PER_PERSON:
        check_dir_target(output)
    else:
        if output == "-":
            raise UsageError(f"{fmt} goes to a file: give -o FILE")
        check_file_target(output)


def export(fused, fmt: str, output: str, persons: list[int] | None = None,
           rate_hz: float | None = None, wide: bool = False) -> ExportSummary:
    """Write the fused file `fused` as `fmt` to `output`; returns what was written."""
    fmt = fmt.lower()
    output = os.fspath(output)
    check_output(fmt, output)
    if wide and fmt != "csv":
        raise UsageError("--wide is for --to csv")
    grid = tracks.load(fused, persons, rate_hz)
    summary = ExportSummary(output, fmt, grid.rate_hz, grid.n_ticks,
                            {pid: len(p.ticks) for pid, p in grid.people.items()})
    if fmt == "csv":
        from kinfuse.bridges.csv_out import write_csv

        summary.rows = write_csv(grid, output, wide)
        summary.files.append(output)
    elif fmt == "c3d":
        from kinfuse.bridges.c3d import write_c3d

        write_c3d(grid, output)
        summary.files.append(output)
    else:
        errors = []
        with atomic_dir(output) as where:
            for pid, person in grid.people.items():
                name = f"person-{pid}.{fmt}"
                path = os.path.join(where, name)
                if fmt == "trc":
                    from kinfuse.bridges.trc import write_trc

                    write_trc(grid, person, path, name)
                else:
                    from kinfuse.bridges.bvh import write_bvh

                    errors.append(write_bvh(grid, person, path)["fk_error_mm"])
                summary.files.append(os.path.join(output, name))
        if errors:
            summary.fk_error_mm = fk_table(np.concatenate(errors), grid.joint_set.joint_names)
    return summary


def fk_table(err: np.ndarray, names) -> dict[str, dict[str, float]]:
    """Per joint (and "all"): median and p95 of the FK error (n, J) in mm."""
    out = {n: {"median": float(np.median(err[:, j])), "p95": float(np.percentile(err[:, j], 95))}
           for j, n in enumerate(names)}
    out["all"] = {"median": float(np.median(err)), "p95": float(np.percentile(err, 95))}
    return out
