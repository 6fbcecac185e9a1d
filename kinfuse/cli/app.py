"""The kinfuse command: global options, subcommand registration, and the one error handler."""

from __future__ import annotations

import sys

import click
import typer
from typer.core import TyperGroup

from kinfuse import __version__
from kinfuse.cli import console
from kinfuse.errors import KinfuseError


class KinfuseGroup(TyperGroup):
    """Turns a KinfuseError anywhere below into one red line and its exit status (2 bad input,
    1 failed operation). Unexpected exceptions keep their traceback."""

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except KinfuseError as e:
            console.error(str(e))
            ctx.exit(e.exit_code)


app = typer.Typer(
    cls=KinfuseGroup,
    help="Room-scale body tracking with several Azure Kinect sensors: record sessions, calibrate "
    "the sensors into one world frame, fuse their skeletons into one list of people, and inspect "
    "any of the files involved.",
    no_args_is_help=True,
    add_completion=False,
    rich_markup_mode="rich",
    context_settings={"help_option_names": ["-h", "--help"]},
)


def _version(value: bool):
    if value:
        print(f"kinfuse {__version__}")
        raise typer.Exit()


@app.callback()
def _global(
    quiet: bool = typer.Option(False, "--quiet", "-q", help="Only errors and warnings on stderr."),
    verbose: bool = typer.Option(False, "--verbose", "-v", help="More detail on stderr."),
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                 help="Print the version and exit."),
):
    console.state["quiet"] = quiet
    console.state["verbose"] = verbose


def _register():
    from kinfuse.cli import calibrate_cmd, fuse_cmd, inspect_cmd, record_cmd

    for module in (record_cmd, calibrate_cmd, fuse_cmd, inspect_cmd):
        module.register(app)


_register()


def main() -> None:
    try:
        app()
    except KeyboardInterrupt:
        console.error("interrupted")
        sys.exit(130)
