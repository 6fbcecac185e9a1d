"""The one rich Console (stderr, for messages and progress) and output helpers for stdout."""

from __future__ import annotations

import contextlib
import sys

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

console = Console(stderr=True, highlight=False)
out = Console(highlight=False)  # tables and data meant for stdout
state = {"quiet": False, "verbose": False}


def info(message: str) -> None:
    """A plain message (paths and sensor ids in it are shown as they are, never as markup)."""
    if not state["quiet"]:
        console.print(escape(message), soft_wrap=True)


def debug(message: str) -> None:
    if state["verbose"]:
        console.print(f"[dim]{message}[/dim]")


def warn(message: str) -> None:
    console.print(f"[yellow]warning:[/yellow] {escape(message)}", soft_wrap=True)


def error(message: str) -> None:
    console.print(f"[red]error:[/red] {escape(message)}", soft_wrap=True)


@contextlib.contextmanager
def progress(description: str, total: float | None = None):
    """Yield a callback `update(done, total=None, note=None)`; draws a bar only on a terminal."""
    if state["quiet"] or not console.is_terminal:
        yield lambda *a, **k: None
        return
    with Progress(
        TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
        TextColumn("{task.fields[note]}"), TimeElapsedColumn(), console=console, transient=True,
    ) as bar:
        task = bar.add_task(description, total=total, note="")

        def update(done, total=None, note=None):
            fields = {"completed": done}
            if total is not None:
                fields["total"] = total
            if note is not None:
                fields["note"] = note
            bar.update(task, **fields)

        yield update


def write_json_line(obj) -> None:
    """One JSON object on its own stdout line (for jq)."""
    import orjson

    sys.stdout.buffer.write(orjson.dumps(obj, option=orjson.OPT_SERIALIZE_NUMPY) + b"\n")
    sys.stdout.buffer.flush()
