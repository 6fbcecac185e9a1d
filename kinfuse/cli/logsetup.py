"""Where the library's `logging` records go: one line each on stderr, through the one Console.

Library modules report their decisions (offsets chosen, flips repaired, tracks born and ended,
calibration stages, live sensors joining) with `logging.getLogger(__name__)` and never print;
this module alone decides what a user sees: warnings always, INFO and DEBUG with -v/--verbose.
"""

from __future__ import annotations

import logging

from kinfuse.cli import console

ROOT = "kinfuse"


class ConsoleHandler(logging.Handler):
    """A record as one line: `warning: ...` like the CLI's own warnings, else `module: ...`
    dimmed (the logger's name without the `kinfuse.` prefix says which part decided)."""

    def emit(self, record: logging.LogRecord) -> None:
        from rich.markup import escape

        try:
            message = " / ".join(x.strip() for x in record.getMessage().splitlines() if x.strip())
        except Exception:  # a bad format string in a log call must not end the command
            self.handleError(record)
            return
        if record.levelno >= logging.ERROR:
            console.console.print(f"[red]error:[/red] {escape(message)}", soft_wrap=True)
        elif record.levelno >= logging.WARNING:
            console.console.print(f"[yellow]warning:[/yellow] {escape(message)}", soft_wrap=True)
        else:
            where = record.name.removeprefix(ROOT + ".")
            console.console.print(f"[dim]{escape(where)}:[/dim] {escape(message)}",
                                  soft_wrap=True)


def configure() -> None:
    """Attach the handler once; the level follows the global flags (-v: DEBUG, else WARNING).
    Called again whenever a flag is seen, before or after the subcommand."""
    logger = logging.getLogger(ROOT)
    if not any(isinstance(h, ConsoleHandler) for h in logger.handlers):
        logger.addHandler(ConsoleHandler())
        logger.propagate = False  # not twice through a root handler someone else configured
    logger.setLevel(logging.DEBUG if console.state["verbose"] else logging.WARNING)
