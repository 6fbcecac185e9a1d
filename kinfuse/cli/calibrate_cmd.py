"""`kinfuse calibrate`: extrinsics for N sensors from skeletons, depth (ICP), a checkerboard or
measured poses; a summary table of how good the result is."""

from __future__ import annotations

from pathlib import Path

import typer

from kinfuse.cli import console
from kinfuse.cli.helptext import KinfuseCommand
from kinfuse.cli.paths import check_paths

BOARD_PANEL = "Checkerboard (--method checkerboard)"


def _board(text: str) -> tuple[int, int]:
    try:
        cols, rows = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise typer.BadParameter(f"expected COLSxROWS inner corners like 9x6, got {text!r}") from None
    return cols, rows


def _pairs(option: str, items: list[str], single_ok: bool = False) -> dict[str, int] | int | None:
    """SENSOR=INT items as a dict; with `single_ok`, one bare INT is returned as such."""
    from kinfuse.errors import UsageError

    if single_ok and len(items) == 1 and "=" not in items[0]:
        try:
            return int(items[0])
        except ValueError:
            pass
    out = {}
    for item in items:
        sensor, sep, value = item.partition("=")
        try:
            if not sep or not sensor:
                raise ValueError
            out[sensor] = int(value)
        except ValueError:
            raise UsageError(f"{option} {item!r}: expected SENSOR=INTEGER, like k1=160") from None
    return out or None


def _fmt(v, digits=1) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return "-" if v != v else f"{v:.{digits}f}"
    return str(v)


def render(result) -> None:
    """The summary table (stdout, not with -q) and the warnings (stderr)."""
    from rich import box
    from rich.table import Table

    ext = result.extrinsics
    from rich.markup import escape

    table = Table(title=escape(f"calibration ({result.method}, reference {result.reference}, "
                               f"world {ext.world.get('frame')})"), title_justify="left",
                  box=box.SIMPLE_HEAD, pad_edge=False)
    icp = any("icp_fitness" in d for d in ext.diagnostics.values())
    chain = len(ext.sensors) > 2  # with two sensors "from" is always the reference
    # Short headers, positions in metres, optional columns: it must fit 80 columns when piped.
    cols = ["sensor", "method"] + (["from"] if chain else []) + ["frames", "rms mm"]
    cols += (["ICP fit", "ICP mm"] if icp else []) + ["x m", "y m", "z m"]
    for col in cols:
        table.add_column(col, justify="left" if col in ("sensor", "method", "from") else "right",
                         no_wrap=True)
    for s in ext.sensors:
        d = ext.diagnostics.get(s, {})
        x, y, z = (round(float(v) / 1000.0, 2) + 0.0 for v in ext.pose(s)[:3, 3])  # no "-0.00"
        row = [s, d.get("method", "-")] + ([d.get("relative_to", "-")] if chain else [])
        row += [_fmt(d.get("frames_used", d.get("frames"))), _fmt(d.get("residual_rms_mm"))]
        if icp:
            row += [_fmt(d.get("icp_fitness"), 2), _fmt(d.get("icp_inlier_rmse_mm"), 1)]
        table.add_row(*map(escape, map(str, row)), f"{x:.2f}", f"{y:.2f}", f"{z:.2f}")
    if not console.state["quiet"]:  # -q: errors and warnings only, like every other command
        console.out.print(table)
    sig = {s: d for s, d in ext.diagnostics.items() if "sigma_trans_mm" in d}
    if sig:
        worst = max(sig, key=lambda s: sig[s]["sigma_trans_mm"])
        d = sig[worst]
        axes = ""
        if "sigma_rot_deg_xyz" in d:
            axes = (f" (x/y/z of {result.reference}: "
                    f"{'/'.join(f'{v:.2f}' for v in d['sigma_rot_deg_xyz'])} deg, "
                    f"{'/'.join(f'{v:.1f}' for v in d['sigma_trans_mm_xyz'])} mm)")
        console.info(f"uncertainty (RMS error, docs/extrinsics.md): worst {worst} "
                     f"{d['sigma_rot_deg']:.2f} deg / {d['sigma_trans_mm']:.1f} mm, stated "
                     f"within {2 * d['sigma_rot_deg'] + 0.05:.2f} deg / "
                     f"{2 * d['sigma_trans_mm'] + 2:.0f} mm{axes}")
    if result.loop_closure:
        worst = max(result.loop_closure, key=lambda e: e["rot_deg"])
        console.info(f"loop closure: worst {worst['rot_deg']:.2f} deg / "
                     f"{max(e['trans_mm'] for e in result.loop_closure):.1f} mm over "
                     f"{len(result.loop_closure)} redundant pair(s)")
    if result.floor:
        f = result.floor
        console.info(f"floor from {f['source']}; reference sensor {f['height_of_reference_mm']:.0f}"
                     " mm above it")
    for w in result.warnings:
        console.warn(w)


def register(app: typer.Typer) -> None:
    @app.command("calibrate", cls=KinfuseCommand)
    def calibrate_cmd(
        inputs: list[Path] = typer.Argument(
            ..., metavar="INPUT", show_default=False,
            help="A session directory written by `kinfuse record` (its session.json lists "
            "every sensor's MKV and body stream; all are used), or body streams, MKV "
            "recordings and capture MCAPs of two or more sensors (grouped by sensor id: stream "
            "header, session.json serial map, file stem); for --method manual, one poses file "
            "(JSON/YAML)."),
        output: Path = typer.Option(..., "--output", "-o", metavar="FILE",
                                    help="Extrinsics JSON to write."),
        method: str = typer.Option(
            "auto", "--method", "-m", metavar="NAME",
            help="auto (planes when every sensor has depth, else skeleton), skeleton, "
            "skeleton-average, icp (the paper's: ICP on the depth around the person), planes "
            "(floor + planar faces matched across sensors), checkerboard or manual."),
        reference: str = typer.Option(None, "--reference", "-r", metavar="SENSOR",
                                      help="Sensor that anchors the world (default: the first)."),
        world: str = typer.Option("floor", "--world", metavar="FRAME",
                                  help="floor (z up, origin on the floor under the reference) or "
                                  "sensor (the reference sensor's frame)."),
        body: list[str] = typer.Option(
            [], "--body", metavar="[SENSOR=]ID",
            help="Body id of the reference person: SENSOR=ID per sensor (repeatable), or one ID "
            "for the reference sensor. Default: the person both see the longest."),
        time_offset: list[str] = typer.Option(
            [], "--time-offset", metavar="SENSOR=USEC",
            help="Add USEC to a sensor's timestamps (overrides its stream header), as for "
            "fuse; repeatable."),
        report: Path = typer.Option(None, "--report", metavar="PNG",
                                    help="Write the calibration picture: the point clouds before "
                                    "and after refinement, the residuals."),
        board: str = typer.Option("9x6", "--board", metavar="COLSxROWS",
                                  help="Checkerboard inner corners.", rich_help_panel=BOARD_PANEL),
        square_mm: float = typer.Option(None, "--square-mm", metavar="MM",
                                        help="Checkerboard square size.",
                                        rich_help_panel=BOARD_PANEL),
    ):
        """Calibrate the sensors into one world frame and write extrinsics.json.

        On a recorded session: the skeletons refined on every sensor's depth (planes; the
        paper's ICP with --method icp) when each MKV has depth, else the skeletons alone. Nothing is written when calibration fails;
        the error says what to record instead.

        \b
        Examples:
          kinfuse calibrate sample_data -o out/extrinsics.json --report out/calib.png
          kinfuse calibrate sample_data/*.bodies.jsonl -o out/skel.json -m skeleton
          kinfuse calibrate examples/poses.yaml -o out/measured.json --method manual
        """
        check_paths({"-o": output, "--report": report}, inputs)
        from kinfuse.calibrate import calibrate

        with console.progress("calibrating") as update:
            result = calibrate(inputs, method=method, reference=reference, world=world,
                               body=_pairs("--body", body, single_ok=True), report=report,
                               progress=update, output=output,
                               time_offsets=_pairs("--time-offset", time_offset),
                               board=_board(board), square_mm=square_mm)
        render(result)
        console.info(f"wrote {output}" + (f" and {report}" if report else "")
                     + f" in {result.seconds:.1f} s")
