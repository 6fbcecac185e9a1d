"""The one rich Console (stderr, for messages and progress) and output helpers for stdout."""

from __future__ import annotations

import contextlib
import sys

from rich.console import Console
from rich.markup import escape
from rich.progress import (
    BarColumn,
    Progress,
    ProgressColumn,
    TaskProgressColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.text import Text

console = Console(stderr=True, highlight=False)
out = Console(highlight=False)  # tables and data meant for stdout
state = {"quiet": False, "verbose": False}


def plural(n: int, one: str, many: str | None = None) -> str:
    """`1 person`, `2 people`, `0 frames`."""
    return f"{n} {one if n == 1 else (many or one + 's')}"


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


class DoneTotalColumn(ProgressColumn):
    """done / total in the unit's terms: `12.3/27.0 MB`, `5.0/20.0 s`, `3/8`; only the count
    while the total is unknown (a unit counted by the library's note then)."""

    def __init__(self, unit: str = "items"):
        super().__init__()
        self.unit = unit

    def render(self, task) -> Text:
        done, total = task.completed, task.total
        if total is None:
            return Text("" if self.unit == "bytes" else f"{done:g}")
        if self.unit == "bytes":
            return Text(f"{done / 1e6:.1f}/{total / 1e6:.1f} MB")
        if self.unit == "s":
            return Text(f"{done:.1f}/{total:.1f} s")
        return Text(f"{done:g}/{total:g}")


def progress_columns(unit: str = "items") -> list:
    """What a bar shows: the share, done / total, the time left (from the rate so far), and
    the library's note; while the total is unknown, the time it has taken instead."""
    return [TextColumn("[bold]{task.description}"), BarColumn(), TaskProgressColumn(),
            DoneTotalColumn(unit), _TimeColumn(), TextColumn("{task.fields[note]}")]


class _TimeColumn(ProgressColumn):
    def __init__(self):
        super().__init__()
        self.left, self.took = TimeRemainingColumn(), TimeElapsedColumn()

    def render(self, task) -> Text:
        if task.total is None:
            return Text.assemble(self.took.render(task), " so far")
        return Text.assemble(self.left.render(task), " left")


@contextlib.contextmanager
def progress(description: str, total: float | None = None, unit: str = "items"):
    """Yield a callback `update(done, total=None, note=None)`; draws a bar only on a terminal.
    unit: what done and total count (bytes, s or items)."""
    if state["quiet"] or not console.is_terminal:
        yield lambda *a, **k: None
        return
    with Progress(*progress_columns(unit), console=console, transient=True) as bar:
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
