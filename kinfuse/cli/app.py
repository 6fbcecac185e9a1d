"""The kinfuse command: global options, subcommand registration, and the one error handler."""

from __future__ import annotations

import sys

import typer
from typer.core import TyperGroup

from kinfuse import __version__
from kinfuse.cli import console, logsetup, signals
from kinfuse.cli.helptext import HelpMixin, add_global_options
from kinfuse.errors import KinfuseError

# typer carries its own copy of click; its UsageError is the base of typer.BadParameter
_UsageError = typer.BadParameter.__mro__[1]


class KinfuseGroup(HelpMixin, TyperGroup):
    """Turns a KinfuseError anywhere below into one red line and its exit status (2 bad input,
    1 failed operation); a signal into one line and 130 / 143; a closed stdout (`| head`) into a
    normal end. Unexpected exceptions keep their traceback. Every subcommand also takes the
    global options (cli/helptext.py)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._fix_help()
        for command in self.commands.values():
            add_global_options(self.params, command)

    def make_context(self, info_name, args, parent=None, **extra):
        try:
            return super().make_context(info_name, args, parent, **extra)
        except _UsageError as e:  # the group's own options (`kinfuse -X`): one line, no panel
            console.error(one_line(f"{e.format_message()} (see {info_name or 'kinfuse'} --help)"))
            sys.exit(2)

    def invoke(self, ctx: typer.Context):
        try:
            return super().invoke(ctx)
        except KinfuseError as e:
            console.error(one_line(str(e)))
            ctx.exit(e.exit_code)
        except _UsageError as e:  # a subcommand's arguments: one line, not a panel
            where = e.ctx.command_path if e.ctx is not None else "kinfuse"
            console.error(one_line(f"{e.format_message()} (see {where} --help)"))
            ctx.exit(2)
        except BrokenPipeError:
            _quiet_stdout()
            ctx.exit(0)
        except KeyboardInterrupt as e:  # a library's wait ends on stop() with a plain one
            signum = getattr(e, "signum", None) or signals.state.signum
            console.error(f"interrupted ({signals.name(signum)})")
            ctx.exit(signals.exit_code(signum))
        except typer.Exit:
            raise
        except Exception as e:
            if signals.requested():  # what an interrupt became on its way (open3d's import
                # turns it into "ImportError: initialization failed"): still an interrupt
                console.error(f"interrupted ({signals.name(signals.state.signum)})")
                ctx.exit(signals.exit_code(signals.state.signum))
            hint = missing_system_library(e)
            if hint is None:
                raise
            console.error(hint)
            ctx.exit(1)


# What a wheel needs of the system and does not bring (open3d links against libusb-1.0).
SYSTEM_LIBRARIES = {"libusb-1.0": "libusb-1.0-0"}


def missing_system_library(e: BaseException) -> str | None:
    """One line saying what to install when an import failed for a missing system library."""
    if not isinstance(e, (ImportError, OSError)):
        return None
    text = str(e)
    for library, package in SYSTEM_LIBRARIES.items():
        if library in text:
            return (f"a library kinfuse uses needs the system library {library}, which is not "
                    f"installed: install it (Debian/Ubuntu: apt-get install {package})")
    return None


def one_line(message: str) -> str:
    """A message of several lines (a YAML parser's, a usage error's) as one."""
    return " / ".join(x.strip() for x in message.splitlines() if x.strip())


def _quiet_stdout() -> None:
    """The reader of stdout went away: point stdout at /dev/null, so that the interpreter's
    last flush does not fail again (the recipe in Python's signal documentation)."""
    import os

    try:
        sys.stdout.flush()
    except (BrokenPipeError, ValueError):
        pass
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):  # stdout without a descriptor (a test runner's buffer)
        pass


app = typer.Typer(
    cls=KinfuseGroup,
    help="Room-scale body tracking with several Azure Kinect sensors: record sessions, calibrate "
    "the sensors into one world frame, fuse their skeletons into one list of people, and inspect "
    "any of the files involved.\n\n"
    "\b\nExamples (from the repository root, writing under out/; `kinfuse COMMAND --help` has "
    "more):\n"
    "  kinfuse calibrate sample_data -o out/extrinsics.json --report out/calib.png\n"
    "  kinfuse fuse sample_data -e out/extrinsics.json -o out/fused.mcap\n"
    "  kinfuse inspect sample_data",
    no_args_is_help=True,
    add_completion=True,  # --install-completion / --show-completion (bash, zsh, fish)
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
    version: bool = typer.Option(False, "--version", "-V", callback=_version, is_eager=True,
                                 help="Print the version and exit."),
):
    console.state["quiet"] = quiet
    console.state["verbose"] = verbose
    logsetup.configure()


def _register():
    from kinfuse.cli import (
        batch_cmd,
        calibrate_cmd,
        export_cmd,
        fuse_cmd,
        inspect_cmd,
        publish_cmd,
        record_cmd,
        surfaces_cmd,
    )

    for module in (record_cmd, calibrate_cmd, fuse_cmd, inspect_cmd, publish_cmd, batch_cmd,
                   export_cmd, surfaces_cmd):
        module.register(app)


_register()


def main() -> None:
    code = 0
    try:
        signals.install()
        app(prog_name="kinfuse")  # also under `python -m kinfuse`: completion keys on the name
    except SystemExit as e:
        code = e.code
    except BaseException as e:  # a signal before or after a command ran, however it came out
        if not (isinstance(e, KeyboardInterrupt) or signals.requested()):
            raise
        signum = getattr(e, "signum", None) or signals.state.signum
        console.error(f"interrupted ({signals.name(signum)})")
        code = signals.exit_code(signum)
    signals.state.exiting = True  # from here a signal ends the process at once, quietly
    if signals.requested():
        if code != 0:  # (0: record's documented stop) typer makes any interrupt 130
            code = signals.exit_code(signals.state.signum)
        signals.finish(code)
    sys.exit(code)
