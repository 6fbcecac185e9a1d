"""`kinfuse surfaces fit`: a surfaces.json from measured corners, touches or pointing."""

from __future__ import annotations

from pathlib import Path

import typer
from rich import box
from rich.markup import escape
from rich.table import Table

from kinfuse.cli import console
from kinfuse.cli.helptext import KinfuseCommand
from kinfuse.errors import UsageError

METHOD_PANEL = "Touch and point methods"


def _pair(text: str | None, flag: str, sep: str = ",") -> tuple[float, float] | None:
    if text is None:
        return None
    parts = text.replace("x", sep).replace(":", sep).split(sep)
    try:
        a, b = (float(x) for x in parts)
    except ValueError:
        raise UsageError(f"{flag} {text!r}: expected two numbers like 3840,2160") from None
    return a, b


def _frames(inputs: list[Path], extrinsics):
    """Fused frames of the inputs: one fused file as it is, else body streams fused first."""
    import tempfile

    from kinfuse.errors import FormatError
    from kinfuse.io.fused import FusedReader

    if len(inputs) == 1:
        try:
            with FusedReader(inputs[0]) as r:
                return list(r), r.info.joint_set
        except FormatError:
            pass  # not a fused file: body streams
    from kinfuse.fuse import fuse_streams

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "fused.jsonl"
        fuse_streams([str(p) for p in inputs], extrinsics, str(out))
        with FusedReader(out) as r:
            return list(r), r.info.joint_set


def register(app: typer.Typer) -> None:
    group = typer.Typer(help="Interactive surfaces (displays) in the tracking world: make "
                        "surfaces.json for `kinfuse fuse --surfaces` (docs/surfaces.md).",
                        no_args_is_help=True)
    app.add_typer(group, name="surfaces")

    @group.command("fit", cls=KinfuseCommand)
    def fit(
        extrinsics: Path = typer.Option(..., "--extrinsics", "-e", metavar="FILE",
                                        help="Sensor poses (from `kinfuse calibrate`)."),
        output: Path = typer.Option(..., "--output", "-o", metavar="FILE",
                                    help="surfaces.json to write."),
        corners: Path = typer.Option(None, "--corners", metavar="FILE", help="Measured "
                                     "corners (YAML or JSON) in the world or a sensor's frame."),
        touch: list[Path] = typer.Option([], "--touch", metavar="INPUT", help="A recording "
                                         "(body streams or a fused file) of a person touching "
                                         "the --px points in order; repeatable."),
        point: list[Path] = typer.Option([], "--point", metavar="INPUT", help="A recording of "
                                         "a person pointing at the --px points in order, from "
                                         "two or more places; repeatable."),
        px: list[str] = typer.Option([], "--px", metavar="U,V", help="A pixel point touched "
                                     "or pointed at, in order; repeatable (3 or more).",
                                     rich_help_panel=METHOD_PANEL),
        pixels: str = typer.Option(None, "--pixels", metavar="W,H", help="The surface's "
                                   "pixels (3840,2160).", rich_help_panel=METHOD_PANEL),
        size_mm: str = typer.Option(None, "--size-mm", metavar="W,H", help="Its physical "
                                    "size, when known.", rich_help_panel=METHOD_PANEL),
        aspect: str = typer.Option(None, "--aspect", metavar="W:H", help="Its physical aspect "
                                   "(default: square pixels).", rich_help_panel=METHOD_PANEL),
        surface_id: str = typer.Option("display", "--id", metavar="ID", help="The surface's "
                                       "id.", rich_help_panel=METHOD_PANEL),
        offset: bool = typer.Option(False, "--offset", help="--point: also store the rays' "
                                    "systematic offset (Mayer et al.); fuse --surfaces then "
                                    "takes it off every pointing ray.",
                                    rich_help_panel=METHOD_PANEL),
        offset_against: Path = typer.Option(None, "--offset-against", metavar="FILE",
                                            help="With --offset: the surfaces file the --px "
                                            "targets are on (say, from --corners); the offset "
                                            "is fitted against it, and it is what is written.",
                                            rich_help_panel=METHOD_PANEL),
    ):
        """Fit the room's surfaces into the tracking world and write surfaces.json.

        \b
        Three methods (one per run):
          --corners FILE   measured corners (from a sensor: frame SENSOR)
          --touch INPUT    a person touches 3+ known pixel points (say, the corners)
          --point INPUT    a person points at 3+ known pixel points from 2+ places
        Every point's residual is printed; points that do not determine the
        rectangle (fewer than 3, in a line, rays from one place) are refused.

        \b
        Examples:
          kinfuse surfaces fit --corners corners.yaml -e extrinsics.json -o out/s.json
          kinfuse surfaces fit --touch touch.fused.jsonl --pixels 3840,2160
            --px 400,300 --px 3440,300 --px 3440,1860 --px 400,1860 (one line)
        """
        from kinfuse.io.extrinsics import read_extrinsics
        from kinfuse.surfaces import fit as fitting
        from kinfuse.surfaces.model import write_surfaces

        methods = [m for m, v in (("--corners", corners), ("--touch", touch),
                                  ("--point", point)) if v]
        if len(methods) != 1:
            raise UsageError("give one method: --corners FILE, --touch INPUT... or --point "
                             "INPUT..." + (f" (got {', '.join(methods)})" if methods else ""))
        ext = read_extrinsics(extrinsics)
        if corners is not None:
            fits = fitting.fit_corners(corners, ext)
        else:
            if pixels is None:
                raise UsageError(f"{methods[0]} needs --pixels W,H")
            points = [_pair(p, "--px") for p in px]
            a = _pair(aspect, "--aspect")
            frames, js = _frames(touch or point, extrinsics)
            args = (surface_id, frames, js, points, _pair(pixels, "--pixels"),
                    _pair(size_mm, "--size-mm"), None if a is None else a[0] / a[1])
            if touch:
                fits = [fitting.fit_touch(*args)]
            else:
                known = None
                if offset_against is not None:
                    from kinfuse.surfaces.model import read_surfaces

                    known = read_surfaces(offset_against).get(surface_id)
                    if known is None:
                        raise UsageError(f"--offset-against {offset_against}: no surface "
                                         f"{surface_id!r} in it")
                fits = [fitting.fit_point(*args, known=known)]
                if known is not None:
                    fits[0].surface = known
        if (offset or offset_against is not None) and not point:
            raise UsageError("--offset is fitted from --point's calibration rays")
        write_surfaces(output, {f.surface.id: f.surface for f in fits},
                       fits[0].pointing_offset if offset else None)
        for f in fits:
            s = f.surface
            table = Table(box=box.SIMPLE_HEAD, title_justify="left",
                          title=f"{escape(s.id)}: {s.width_mm:.0f} x {s.height_mm:.0f} mm, "
                                f"{s.pixels[0]:g} x {s.pixels[1]:g} px")
            for name in ("point", "x mm", "y mm", "z mm", "residual mm"):
                table.add_column(name, justify="right")
            for k, (p, r) in enumerate(zip(f.points_mm.tolist(), f.residuals_mm, strict=True)):
                table.add_row(str(k + 1), *(f"{v:.0f}" for v in p), f"{r:.1f}")
            if f.notes:
                table.caption = escape("; ".join(f.notes))
                table.caption_justify = "left"
            if not console.state["quiet"]:
                console.console.print(table)
        console.info(f"wrote {output}")
