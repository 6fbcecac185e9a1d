"""`kinfuse publish` (recorded body streams as a live rig) and `kinfuse router` (a Zenoh router)."""

from __future__ import annotations

from pathlib import Path

import typer
from rich import box
from rich.markup import escape
from rich.table import Table

from kinfuse.cli import console
from kinfuse.cli.helptext import KinfuseCommand
from kinfuse.cli.live_options import connect_option, listen_option
from kinfuse.errors import UsageError


def _table(summary) -> Table:
    table = Table(box=box.SIMPLE_HEAD, padding=(0, 1), title_justify="left",
                  title=f"published rig {escape(summary.rig)}: {summary.passes} pass(es), "
                        f"{summary.wall_s:.1f} s")
    for name in ("sensor", "frames", "first s", "last s"):
        table.add_column(name, justify="left" if name == "sensor" else "right",
                         style="bold cyan" if name == "sensor" else None)
    for sensor, s in summary.sensors.items():
        first, last = s["first_usec"], s["last_usec"]
        table.add_row(escape(sensor), str(s["frames"]),
                      "-" if first is None else f"{first / 1e6:.2f}",
                      "-" if last is None else f"{last / 1e6:.2f}")
    return table


def _parse_offsets(items: list[str]) -> dict[str, int]:
    offsets = {}
    for item in items:
        sensor, _, value = item.partition("=")
        try:
            offsets[sensor] = int(value)
        except ValueError:
            raise UsageError(f"--time-offset {item!r}: expected SENSOR=USEC (like "
                             "sensor1=100000)") from None
        if not sensor or not abs(offsets[sensor]) <= 10**12:
            raise UsageError(f"--time-offset {item!r}: expected SENSOR=USEC with |USEC| <= 1e12")
    return offsets


def register(app: typer.Typer) -> None:
    @app.command("publish", cls=KinfuseCommand)
    def publish(
        streams: list[Path] = typer.Argument(
            ..., metavar="STREAM", show_default=False, help="Body streams (.bodies.jsonl, "
            "offline_processor .json, NTU .skeleton, capture .mcap with all its sensors): one "
            "sensor each."),
        rig: str = typer.Option(..., "--rig", metavar="NAME", help="Rig name: the streams go "
                                "out as kinfuse/NAME/<sensor>/bodies."),
        speed: float = typer.Option(1.0, "--speed", metavar="X", help="Times real time (0: as "
                                    "fast as possible, once a subscriber of every sensor is "
                                    "there, 10 s at most)."),
        loop: bool = typer.Option(False, "--loop", help="Start again after the last frame, "
                                  "timestamps running on (until Ctrl-C)."),
        time_offset: list[str] = typer.Option([], "--time-offset", metavar="SENSOR=USEC",
                                              help="Pace SENSOR as if its clock were USEC off "
                                              "the master's (default: its header's "
                                              "time_offset_usec); repeatable. Another value "
                                              "makes its frames come that much late (or "
                                              "early), as from a PC whose tracking lags."),
        listen: list[str] = listen_option(),
        connect: list[str] = connect_option(),
    ):
        """Replay recorded body streams as a live rig over Zenoh, paced by their timestamps.

        Every frame is published, frames without bodies too, as a sensor PC running `kinfuse
        record --publish` would; a fuser (`kinfuse fuse --subscribe RIG`) on any machine of
        the network fuses them. Ctrl-C stops (exit 130).

        \b
        Examples (the first meets `fuse --subscribe a ... -c tcp/127.0.0.1:7448`, the second a `fuse --subscribe lab ...` on the LAN):
          kinfuse publish sample_data/*.jsonl --rig a --speed 0 -l tcp/127.0.0.1:7448
          kinfuse publish sample_data/*.jsonl --rig lab --loop   # runs until Ctrl-C
        """
        from kinfuse.cli import signals
        from kinfuse.transport.replay import publish_streams

        with console.progress("publishing") as update, signals.cooperative() as stop:
            summary = publish_streams([str(s) for s in streams], rig, speed=speed, loop=loop,
                                      listen=listen, connect=connect, stop=stop, progress=update,
                                      time_offsets=_parse_offsets(time_offset))
        if not console.state["quiet"]:
            console.console.print(_table(summary))
        for w in summary.warnings:
            console.warn(w)
        if summary.interrupted or signals.requested():
            # the way a --loop ends: a summary, not an error (exit 130 says how it ended)
            signum = signals.state.signum
            console.info(f"stopped by {signals.name(signum)} after "
                         f"{sum(s['frames'] for s in summary.sensors.values())} frames")
            raise typer.Exit(signals.exit_code(signum))

    @app.command("router", cls=KinfuseCommand)
    def router(
        seconds: float = typer.Option(None, "--seconds", metavar="S", help="Stop after S "
                                      "seconds (default: run until Ctrl-C)."),
        listen: list[str] = listen_option(),
        connect: list[str] = connect_option(),
    ):
        """Run a Zenoh router, for sites whose network does not pass multicast.

        Publishers and fusers then `--connect` to it. Without --listen it listens on Zenoh's
        default tcp/[::]:7447. Runs until Ctrl-C (exit 130) or --seconds.

        \b
        Examples:
          kinfuse router --listen tcp/0.0.0.0:7447   # runs until Ctrl-C
          kinfuse router --listen tcp/127.0.0.1:7449 --seconds 1
        """
        import time

        from kinfuse.cli import signals
        from kinfuse.transport.session import run_router

        if seconds is not None and not 0 < seconds <= 1e9:
            raise UsageError(f"--seconds must be a number from 0 to 1e9, got {seconds}")
        end = None if seconds is None else time.monotonic() + seconds
        with signals.cooperative() as requested:
            run_router(listen, connect,
                       stop=lambda: requested() or (end is not None and time.monotonic() >= end),
                       on_ready=lambda: console.info(
                           f"router listening on "
                           f"{', '.join(listen) or 'tcp/[::]:7447 (Zenoh default)'}"))
        if not signals.requested():
            return
        signum = signals.state.signum
        console.error(f"interrupted ({signals.name(signum)})")
        raise typer.Exit(signals.exit_code(signum))
