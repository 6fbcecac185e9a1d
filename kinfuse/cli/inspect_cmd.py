"""`kinfuse inspect`: what is in a capture, body stream, extrinsics or fused file."""

from __future__ import annotations

from pathlib import Path

import typer
from rich import box
from rich.markup import escape
from rich.table import Table

from kinfuse.cli import console
from kinfuse.cli.helptext import KinfuseCommand
from kinfuse.errors import UsageError

# Shown first, in this order; everything else follows alphabetically.
_LEAD = ("kind", "sensor", "serial", "joint_set", "frames", "duration_s", "mean_fps", "gaps",
         "dropped_frames", "out_of_order", "duplicate_timestamps")


def _fmt(value) -> str:
    if isinstance(value, dict):
        return ", ".join(f"{k}: {_fmt(v)}" for k, v in value.items())
    if isinstance(value, list):
        if value and isinstance(value[0], dict):
            return "; ".join(_fmt(v) for v in value)
        if len(value) > 12:
            return f"{', '.join(map(str, value[:12]))}, ... ({len(value)} in all)"
        return ", ".join(map(str, value))
    return "-" if value is None else str(value)


def _table(summary: dict) -> Table:
    table = Table(title=escape(summary["path"]), title_justify="left", show_header=False, box=None,
                  padding=(0, 2))
    table.add_column(style="bold cyan", no_wrap=True)
    table.add_column(overflow="fold")
    keys = [k for k in _LEAD if k in summary] + sorted(
        k for k in summary if k not in _LEAD and k not in ("path", "warnings", "sensors", "pairs")
        and not k.startswith("_"))
    for k in keys:
        if k == "tracks":
            for t in summary[k]:
                size = f" {t['width']}x{t['height']}" if t.get("width") else ""
                table.add_row(escape(f"track {t['name']}"),
                              escape(f"{t.get('fourcc') or t['codec']}{size}, "
                                     f"{t.get('mode') or '-'}, {t.get('frames', '?')} frames"))
        else:
            table.add_row(escape(k), escape(_fmt(summary[k])))
    if isinstance(summary.get("sensors"), dict):  # extrinsics
        for s, d in summary["sensors"].items():
            table.add_row(escape(f"sensor {s}"), escape(_fmt(d)))
        for p in summary.get("pairs", []):
            table.add_row(escape(" - ".join(p["sensors"])),
                          f"{p['distance_mm']} mm apart, {p['angle_deg']} deg")
    elif "sensors" in summary:
        table.add_row("sensors", escape(_fmt(summary["sensors"])))
    return table


_STUDY = (("session", "session"), ("status", "status"), ("frames", "frames"),
          ("people", "people"), ("method", "calib"), ("rms_mm", "rms"), ("sigma_mm", "sigma"),
          ("loop_deg", "loop"), ("flip_repairs", "flips"), ("warnings", "warn"),
          ("error", "error"))


def _study_table(summary: dict) -> Table:
    """A batch directory: one row per session."""
    table = Table(title=escape(f"{summary['path']}: {summary['sessions']} sessions, "
                               f"{summary['ok']} ok, {summary['failed']} failed, "
                               f"{summary['skipped']} skipped (done before)"),
                  title_justify="left", box=box.SIMPLE_HEAD, padding=(0, 1),
                  collapse_padding=True, caption_justify="left",
                  caption="calib: method; rms: calibration residual, mm; sigma: its stated "
                  "1-sigma, mm; loop: loop-closure error, deg (the worst sensor each); flips: "
                  "bodies whose left/right fusion repaired; warn: warnings")
    for key, head in _STUDY:
        table.add_column(head, justify="left" if key in ("session", "status", "method", "error")
                         else "right", style="bold cyan" if key == "session" else None,
                         no_wrap=key != "error", overflow="fold",
                         min_width=5 if key == "error" else None)
    for row in summary["rows"]:
        table.add_row(*(escape(_fmt(round(v, 1) if isinstance(v, float) else v))
                        for v in (row[k] for k, _ in _STUDY)))
    return table


def _score_table(path: str, figures: dict, fused_bodies: int | None = None) -> Table:
    table = Table(title=escape(f"{path} against ground truth"), title_justify="left")
    table.add_column("figure", style="bold cyan")
    table.add_column("value", justify="right")
    for k, v in figures.items():
        table.add_row(escape(k), f"{v:.4g}" if isinstance(v, float) else escape(_fmt(v)))
    table.caption = escape(person_frames_note(figures, fused_bodies))
    table.caption_justify = "left"
    return table


def person_frames_note(figures: dict, fused_bodies: int | None) -> str:
    """Why this person_frames is not the file's: here the truth's people seen by a sensor,
    there the fused bodies; the difference is the missed, duplicated and unmatched ones."""
    seen = int(figures.get("person_frames", 0))
    note = "person_frames: the truth's people seen by at least one sensor, frame by frame"
    if fused_bodies is None or fused_bodies == seen:
        return note
    missed = round(figures.get("missed_rate", 0.0) * seen)
    extra = fused_bodies - (seen - missed)
    return (f"{note}; the file's person_frames ({fused_bodies}) counts its fused bodies: "
            f"{seen} - {missed} missed" + (f" + {extra} more (duplicates, ghosts)" if extra
                                            else ""))


def register(app: typer.Typer) -> None:
    @app.command("inspect", cls=KinfuseCommand)
    def inspect_cmd(
        paths: list[Path] = typer.Argument(..., metavar="PATH", show_default=False, help="Files or session directories: body streams "
                                           "(.bodies.jsonl, offline_processor .json, NTU .skeleton), "
                                           ".mkv, .mcap, extrinsics .json, fused .jsonl."),
        as_json: bool = typer.Option(False, "--json", help="One JSON object per input per line on stdout."),
        plot: Path = typer.Option(None, "--plot", metavar="PNG", help="Write a top-view PNG: sensors with fields of "
                                  "view, body trajectories per sensor or person."),
        truth: Path = typer.Option(None, "--truth", metavar="DIR", help="A simulated session directory: score the "
                                   "fused file(s) against its ground truth."),
        fail_if: list[str] = typer.Option([], "--fail-if", metavar="RULE", help="With --truth: exit 1 when a figure "
                                          "crosses a bound, e.g. 'duplicate_rate>0.005'. Repeatable."),
    ):
        """Summarise files before trusting them: timing, gaps, bodies, confidences, modes, poses.

        \b
        Examples:
          kinfuse inspect sample_data
          kinfuse inspect sample_data/sensor0.mkv --json | jq .serial
          kinfuse inspect sample_data --plot out/top_view.png
          kinfuse inspect out/fused.jsonl --truth sample_data  # scored
        """
        from kinfuse.inspect import inspect_path, plot_inputs, plot_top_view

        if fail_if and truth is None:
            raise UsageError("--fail-if needs --truth SESSION_DIR")
        if plot is not None:
            plot_inputs(paths)  # nothing to draw: say so before printing any table
        summaries = []
        with console.progress("reading", unit="bytes") as update:
            for p in paths:
                summaries += inspect_path(p, progress=lambda done, total=None, p=p: update(
                    done, total=total, note=str(p)))
        for s in summaries:
            for w in s.get("warnings", []):
                console.warn(w)
            if as_json:
                console.write_json_line(s)
            elif s["kind"] == "batch":
                console.out.print(_study_table(s))
            else:
                console.out.print(_table(s))
                console.out.print()
        failed = []
        if truth is not None:
            from kinfuse.score import check_gates, score_fused

            fused = [s["path"] for s in summaries if s["kind"] == "fused"]
            bodies = {s["path"]: s.get("person_frames") for s in summaries if s["kind"] == "fused"}
            if not fused:
                raise UsageError("--truth needs a fused .jsonl among the inputs")
            for path in fused:
                figures = score_fused(path, truth)
                if as_json:
                    console.write_json_line({"path": path, "kind": "score", **figures})
                else:
                    console.out.print(_score_table(path, figures, bodies.get(path)))
                failed += [f"{path}: {g}" for g in check_gates(figures, fail_if)]
        if plot is not None:
            notes: list[str] = []
            written = plot_top_view(paths, plot, notes=notes)
            for note in notes:
                console.info(note)
            console.info(f"wrote {written}")
        for f in failed:
            console.error(f"quality gate failed: {f}")
        if failed:
            raise typer.Exit(1)
