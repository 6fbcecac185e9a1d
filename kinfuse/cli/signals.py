"""SIGINT and SIGTERM for every command: exit 130 / 143 with one line, outputs closed validly.

Outside a `cooperative()` block a signal raises Interrupted (a KeyboardInterrupt), which unwinds
through every writer's context manager: unfinished outputs are removed. Inside one (fuse, whose
outputs are streams worth keeping) the first signal only sets a flag that the library polls
between frames (`requested`), so that the current frame is finished and every output gets its
proper end (an MCAP its footer); a second signal raises Interrupted.
"""

from __future__ import annotations

import contextlib
import signal
import threading

from kinfuse.cli import console

SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Interrupted(KeyboardInterrupt):
    def __init__(self, signum: int = signal.SIGINT):
        super().__init__(signum)
        self.signum = signum


class _State:
    signum: int | None = None
    cooperative = 0


state = _State()


def requested() -> bool:
    """True once a signal asked the running command to stop."""
    return state.signum is not None


def exit_code(signum: int | None) -> int:
    return 128 + int(signum or signal.SIGINT)


def name(signum: int | None) -> str:
    return signal.Signals(signum or signal.SIGINT).name


def _handle(signum, frame):
    first = state.signum is None
    if first:
        state.signum = signum
    if state.cooperative and first:
        console.warn(f"{name(signum)}: stopping after the current frame (again to abandon)")
        return
    raise Interrupted(signum)


def install() -> None:
    """Route SIGINT and SIGTERM through `_handle` (main thread only, as Python requires)."""
    state.signum = None
    if threading.current_thread() is threading.main_thread():
        for s in SIGNALS:
            signal.signal(s, _handle)


@contextlib.contextmanager
def cooperative():
    """Within: a first signal sets `requested()` instead of raising."""
    state.cooperative += 1
    try:
        yield requested
    finally:
        state.cooperative -= 1
