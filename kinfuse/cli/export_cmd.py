"""`kinfuse export`: fused people to CSV, TRC (OpenSim), C3D or BVH (kinfuse.bridges.export)."""

from __future__ import annotations

from pathlib import Path

import typer

from kinfuse.cli import console
from kinfuse.cli.helptext import KinfuseCommand
from kinfuse.cli.paths import check_paths


def register(app: typer.Typer) -> None:
    @app.command("export", cls=KinfuseCommand)
    def export(
        fused: Path = typer.Argument(..., metavar="FUSED", show_default=False,
                                     help="A fused file: fused.jsonl or fused.mcap."),
        to: str = typer.Option(..., "--to", metavar="FORMAT", help="csv, trc (OpenSim / "
                               "Pose2Sim markers), c3d (biomechanics) or bvh (animation)."),
        output: str = typer.Option(..., "--output", "-o", metavar="OUT", help="A file for csv "
                                   "and c3d; a directory for trc and bvh (one "
                                   "person-<id>.trc / .bvh per person)."),
        person: list[int] = typer.Option([], "--person", metavar="ID", help="Only this "
                                         "person (repeatable; default: everyone)."),
        rate: float = typer.Option(None, "--rate", metavar="HZ", help="Resample to HZ "
                                   "(linear, never across a person's gaps; default: the "
                                   "fused file's own frame rate, values as fused)."),
        wide: bool = typer.Option(False, "--wide", help="CSV: one row per frame and person "
                                  "(default: per frame, person and joint)."),
    ):
        """Write fused people for the tools other fields use: CSV, TRC, C3D, BVH.

        Joints keep their k4abt names (PELVIS, SPINE_NAVEL, ...), positions the fused world's
        mm and axes. docs/bridges.md says how each format carries gaps, people entering and
        leaving, and ids.

        \b
        Examples (out/fused.jsonl from `kinfuse fuse ... -o out/fused.jsonl`):
          kinfuse export out/fused.jsonl --to csv -o out/people.csv
          kinfuse export out/fused.jsonl --to csv --wide --rate 10 -o out/wide.csv
          kinfuse export out/fused.jsonl --to c3d -o out/people.c3d
          kinfuse export out/fused.jsonl --to trc -o out/markers
          kinfuse export out/fused.jsonl --to bvh -o out/animation --person 1
        """
        # trc and bvh write a directory of files, the others one file
        check_paths({"-o": output}, [fused],
                    directory_output="-o" if str(to).lower() in ("trc", "bvh") else None)
        from kinfuse.bridges.export import export as run

        summary = run(fused, to, output, persons=person or None, rate_hz=rate, wide=wide)
        people = ", ".join(f"{pid} ({n} frames)" for pid, n in summary.people.items())
        console.info(f"{summary.format}: {len(summary.people)} people, {summary.frames} frames "
                     f"at {summary.rate_hz:.3g} Hz: {people}")
        if summary.fk_error_mm:
            e = summary.fk_error_mm["all"]
            console.info(f"bvh skeleton vs fused joints: median {e['median']:.1f} mm, p95 "
                         f"{e['p95']:.1f} mm")
        for f in summary.files[:10]:
            console.info(f"wrote {f}")
        if len(summary.files) > 10:
            console.info(f"... and {len(summary.files) - 10} more files in {output}")
