"""`kinfuse inspect`: what is in a capture, body stream, extrinsics or fused file."""

from __future__ import annotations

from pathlib import Path

import typer
from rich import box
from rich.markup import escape
from rich.table import Table

from kinfuse.cli import console
from kinfuse.cli.helptext import KinfuseCommand
from kinfuse.cli.paths import check_paths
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
        surfaces: Path = typer.Option(None, "--surfaces", metavar="FILE", help="surfaces.json: "
                                      "per person pointing episodes, dwell and time per zone of "
                                      "the fused input(s); --plot: heatmaps per surface."),
        extrinsics: Path = typer.Option(None, "--extrinsics", "-e", metavar="FILE",
                                        help="With a surfaces.json input: the sensors too."),
    ):
        """Summarise files before trusting them: timing, gaps, bodies, confidences, modes, poses.

        \b
        Examples:
          kinfuse inspect sample_data
          kinfuse inspect sample_data/sensor0.mkv --json | jq .serial
          kinfuse inspect sample_data --plot out/top_view.png
          kinfuse inspect out/fused.jsonl --truth sample_data  # scored
        """
        check_paths({"--plot": plot}, [*paths, truth, surfaces, extrinsics])
        from kinfuse.inspect import inspect_path, plot_inputs, plot_top_view
        from kinfuse.surfaces.report import is_surfaces_file

        if any(is_surfaces_file(p) for p in paths) or surfaces is not None:
            return _inspect_surfaces(paths, surfaces, extrinsics, plot, as_json)
        if extrinsics is not None:
            raise UsageError("-e/--extrinsics goes with a surfaces.json input")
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


def _inspect_surfaces(paths, surfaces, extrinsics, plot, as_json) -> None:
    """`inspect surfaces.json [-e E] [--plot P]` and `inspect FUSED --surfaces S [--plot P]`."""
    from kinfuse.surfaces import report
    from kinfuse.surfaces.model import read_surfaces

    ext = None
    if extrinsics is not None:
        from kinfuse.io.extrinsics import read_extrinsics

        ext = read_extrinsics(extrinsics)
    files = [p for p in paths if report.is_surfaces_file(p)]
    others = [p for p in paths if p not in files]
    if surfaces is None:
        if others:
            raise UsageError(f"{others[0]}: inspect a surfaces.json alone, or fused files with "
                             "--surfaces")
        for p in files:
            summary = report.summarize_surfaces(p, ext)
            if as_json:
                console.write_json_line(summary)
                continue
            table = Table(title=escape(str(p)), title_justify="left")
            for name in ("surface", "size mm", "pixels", "centre mm", "facing"):
                table.add_column(name)
            if ext is not None:
                table.add_column("sensors: distance mm, in front of it")
            for sid, s in summary["surfaces"].items():
                row = [escape(sid), "x".join(f"{v:.0f}" for v in s["size_mm"]),
                       "x".join(f"{v:g}" for v in s["pixels"]),
                       ", ".join(f"{v:.0f}" for v in s["centre_mm"]),
                       ", ".join(f"{v:.2f}" for v in s["facing"])]
                if ext is not None:
                    row.append(escape("; ".join(
                        f"{n} {d['distance_mm']:.0f}, {'yes' if d['in_front'] else 'NO'}"
                        for n, d in s["sensors"].items())))
                table.add_row(*row)
            console.out.print(table)
            if plot is not None:
                console.info(f"wrote {report.plot_surfaces(summary, read_surfaces(p), ext, plot)}")
        return
    if files:
        raise UsageError(f"{files[0]}: give the surfaces file with --surfaces, not as an input")
    surf = read_surfaces(surfaces)
    for p in others:
        rep = report.person_report(p, surf)
        if as_json:
            console.write_json_line({k: v for k, v in rep.items() if k != "hits"} | {"people": {
                pid: {k: v for k, v in person.items() if k != "zones"}
                for pid, person in rep["people"].items()}})
        else:
            for pid, person in rep["people"].items():
                table = Table(title=escape(f"{p}: person {pid}, {person['frames']} frames, "
                                           f"{person['first_s']:.1f}-{person['last_s']:.1f} s"),
                              title_justify="left")
                for name in ("pointing ends s", "held s", "surface", "hand", "median px"):
                    table.add_column(name, justify="right")
                for e in person["pointing"]:
                    table.add_row(f"{e['end_s']:.1f}", f"{e['seconds']:.1f}",
                                  escape(str(e["surface"])), e["hand"],
                                  "-" if e["px"] is None else ", ".join(f"{v:.0f}" for v in e["px"]))
                looking = ", ".join(f"{k} {v:.1f} s" for k, v in person["looking_s"].items())
                zones = ", ".join(f"{k} {v:.1f} s" for k, v in person["zone_s"].items())
                table.caption = escape(f"looking: {looking or '-'}; zones: {zones or '-'}")
                table.caption_justify = "left"
                console.out.print(table)
        if plot is not None:
            console.info(f"wrote {report.plot_report(rep, plot)}")
