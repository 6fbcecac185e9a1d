"""`kinfuse batch`: calibrate and fuse many session directories, locally or on Dask."""

from __future__ import annotations

import os
import shlex
from pathlib import Path

import typer
from rich import box
from rich.markup import escape
from rich.table import Table

from kinfuse.cli import console
from kinfuse.cli.helptext import KinfuseCommand
from kinfuse.cli.paths import check_paths
from kinfuse.errors import UsageError

# fuse's options a batch passes through: what a file fuse takes, minus its inputs and output
PASSED = {"matcher", "paper_exact", "rate", "reference", "time_offset", "max_gap", "max_jump",
          "lookahead", "isolated", "weights", "area", "min_distance", "max_range",
          "with_inputs"}
REFUSED_TOKENS = ("-e", "--extrinsics", "-o", "--output")
# typer carries its own copy of click: the base of its usage errors, as app.py finds it
_CLICK_ERROR = typer.BadParameter.__mro__[2]


def fuse_keywords(text: str | None) -> dict:
    """`--fuse-options "..."` as fuse_streams keywords, parsed by fuse's own option parser, so
    every option is checked and means exactly what it means to `kinfuse fuse`."""
    if not text:
        return {}
    from kinfuse.cli import fuse_cmd
    from kinfuse.cli.app import app

    try:
        args = shlex.split(text)
    except ValueError as e:
        raise UsageError(f"--fuse-options {text!r}: {e}") from None
    for a in args:
        if a in ("-h", "--help"):
            raise UsageError("--fuse-options: see kinfuse fuse --help for the options to pass")
        if a in REFUSED_TOKENS or a.startswith(("--extrinsics=", "--output=")) or (
                a[:2] in ("-e", "-o") and not a.startswith("--")):
            raise UsageError(f"--fuse-options: {a} is not for a batch (each session's "
                             "extrinsics and outputs are the batch's own; use -e and -o of "
                             "kinfuse batch)")
    command = typer.main.get_command(app).commands["fuse"]
    try:
        ctx = command.make_context("fuse", [*args, "-e", os.devnull])
    except _CLICK_ERROR as e:
        raise UsageError(f"--fuse-options: {e.format_message()}") from None
    p = ctx.params
    if p.get("streams"):
        raise UsageError(f"--fuse-options: {' '.join(map(str, p['streams']))}: the inputs are "
                         "each session's body streams; give no streams here")
    for name in p:
        given = ctx.get_parameter_source(name).name == "COMMANDLINE"
        if given and name not in PASSED and name != "extrinsics":
            raise UsageError(f"--fuse-options: --{name.replace('_', '-')} is not for a batch of "
                             "recorded sessions")
    kw = {"matcher": p["matcher"] or ("paper" if p["paper_exact"] else "tracked"),
          "rate_hz": p["rate"], "reference": p["reference"], "max_gap_ms": p["max_gap"],
          "max_jump_s": p["max_jump"], "lookahead_s": p["lookahead"], "isolated": p["isolated"],
          "weights": fuse_cmd._parse_weights(p["weights"]),
          "time_offsets": fuse_cmd._parse_offsets(p["time_offset"]),
          "min_distance_mm": p["min_distance"], "max_range_mm": p["max_range"] or None,
          "paper_exact": p["paper_exact"], "with_inputs": p["with_inputs"]}
    from kinfuse.fuse.pipeline import ISOLATED, MATCHERS

    if kw["matcher"] not in MATCHERS:
        raise UsageError(f"--fuse-options: --matcher {kw['matcher']!r}: expected "
                         f"{' or '.join(MATCHERS)}")
    if kw["isolated"] is not None and kw["isolated"] not in ISOLATED:
        raise UsageError(f"--fuse-options: --isolated {kw['isolated']!r}: expected "
                         f"{', '.join(ISOLATED)}")
    if p["area"] is not None:  # absolute: a Dask worker may run in another directory
        kw["area"] = str(Path(p["area"]).resolve())
    return kw


def _table(results: dict) -> Table:
    table = Table(box=box.SIMPLE_HEAD, padding=(0, 1), title_justify="left",
                  title=f"batch of {len(results)} session{'s' * (len(results) != 1)}")
    for col in ("session", "status", "s", "frames", "people", "calib rms mm", "error"):
        table.add_column(col, justify="left" if col in ("session", "status", "error")
                         else "right", style="bold cyan" if col == "session" else None)
    for name, r in results.items():
        fuse = r.get("fuse") or {}
        sensors = (r.get("calibration") or {}).get("sensors") or {}
        rms = [s["residual_rms_mm"] for s in sensors.values()
               if isinstance(s.get("residual_rms_mm"), int | float)]
        style = {"ok": "green", "failed": "red", "skipped": "dim"}[r["status"]]
        table.add_row(escape(name), f"[{style}]{r['status']}[/{style}]",
                      "-" if r.get("seconds") is None else f"{r['seconds']:.1f}",
                      str(fuse.get("frames", "-")), str(fuse.get("people", "-")),
                      f"{max(rms):.1f}" if rms else "-", escape(r.get("error") or ""))
    return table


def _progress_display():
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    return Progress(TextColumn("[bold]batch"), BarColumn(), MofNCompleteColumn(),
                    TextColumn("{task.fields[note]}"), TimeElapsedColumn(),
                    TextColumn("left"), TimeRemainingColumn(), console=console.console,
                    transient=True)


def register(app: typer.Typer) -> None:
    @app.command("batch", cls=KinfuseCommand)
    def batch(
        sessions: list[Path] = typer.Argument(..., metavar="SESSION_DIR", show_default=False,
                                              help="Session directories written by `kinfuse "
                                              "record`; each one's outputs go to "
                                              "OUT_DIR/<its name>."),
        out_dir: Path = typer.Option(..., "--output", "-o", metavar="OUT_DIR",
                                     help="Where results go (created if missing)."),
        method: str = typer.Option(None, "--calibrate", metavar="METHOD",
                                   help="Calibrate each session with METHOD (as `kinfuse "
                                   "calibrate --method`; default auto)."),
        extrinsics: Path = typer.Option(None, "--extrinsics", "-e", metavar="FILE",
                                        help="Use these extrinsics for every session instead "
                                        "of calibrating each."),
        fuse_options: str = typer.Option(None, "--fuse-options", metavar='"..."',
                                         help="Options passed to every fuse, as for `kinfuse "
                                         "fuse` (not its inputs, -e or -o)."),
        output_format: str = typer.Option("jsonl", "--format", metavar="FMT",
                                          help="Fused output per session: jsonl or mcap."),
        workers: int = typer.Option(None, "--workers", "-j", metavar="N", min=1, max=1024,
                                    help="Local processes at once (default: the CPU count)."),
        dask: str = typer.Option(None, "--dask", metavar="ADDRESS",
                                 help="Run on this dask.distributed scheduler (tcp://host:8786) "
                                 "instead; every worker must see the paths. Needs "
                                 "`pip install 'kinfuse[cluster]'`."),
        retry: int = typer.Option(0, "--retry", metavar="N", min=0, max=100,
                                  help="Try a session again up to N times when its worker was "
                                  "lost or failed unexpectedly (bad input is never retried)."),
    ):
        """Calibrate and fuse many sessions: one task per session directory, results and a
        study table in OUT_DIR.

        Each session gets OUT_DIR/<name>/extrinsics.json, fused.jsonl (or .mcap) and
        summary.json; OUT_DIR/batch.json lists every session's status, error and figures
        (`kinfuse inspect OUT_DIR` shows them). A rerun skips sessions whose inputs and options
        are unchanged. A failing session does not stop the others; the exit status is 1 if
        any failed.

        \b
        Examples (from the repository root, writing under out/):
          kinfuse batch sample_data -o out/study --calibrate skeleton
          kinfuse batch sample_data -o out/b2 --fuse-options=--rate=15
          kinfuse inspect out/study
        """
        if method is not None and extrinsics is not None:
            raise UsageError("give --calibrate METHOD or -e FILE, not both")
        if dask is not None and workers is not None:
            raise UsageError("--workers is for local processes; a Dask cluster has its own")
        check_paths({"-o": out_dir}, [*sessions, extrinsics], directory_output="-o")
        from kinfuse.batch import plan_batch, run_batch

        plan = plan_batch(sessions, out_dir, method=method or "auto", extrinsics=extrinsics,
                          fuse_options=fuse_keywords(fuse_options), output_format=output_format)
        if plan.skipped:
            console.info(f"{len(plan.skipped)} of {len(plan.skipped) + len(plan.tasks)} "
                         "sessions done before with the same inputs and options: skipped")
        if console.state["quiet"] or not console.console.is_terminal:
            results = run_batch(plan, workers=workers, dask=dask, retry=retry)
        else:
            with _progress_display() as bar:
                task = bar.add_task("batch", total=len(plan.tasks) + len(plan.skipped), note="")

                def update(c):
                    bar.update(task, completed=c["done"],
                               note=f"ok {c['done'] - c['failed']} · failed {c['failed']} · "
                                    f"running {c['running']}")

                results = run_batch(plan, workers=workers, dask=dask, retry=retry,
                                    progress=update)
        if not console.state["quiet"]:
            console.out.print(_table(results))
        failed = [n for n, r in results.items() if r["status"] == "failed"]
        console.info(f"wrote {out_dir / 'batch.json'}")
        if failed:
            console.error(f"{len(failed)} of {len(results)} sessions failed: "
                          + ", ".join(failed[:5]) + (" ..." if len(failed) > 5 else ""))
            raise typer.Exit(1)
