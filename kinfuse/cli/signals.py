"""SIGINT, SIGTERM and SIGHUP for every command: exit 130 / 143 / 129 with one line, within 2 s
whatever the command is doing, with no output left half-written and no child process left.

Outside a `cooperative()` block a signal raises Interrupted (a KeyboardInterrupt), which unwinds
through every writer's context manager: unfinished outputs are removed. Inside one (fuse, whose
outputs are streams worth keeping; record, whose files are finished) the first signal only sets
a flag that the library polls between frames (`requested`), so that the current frame is
finished and every output gets its proper end (an MCAP its footer); a second signal raises
Interrupted (the outputs are abandoned at once). Once Interrupted is raised, later signals do
not raise again: the unwinding (removing a temporary file, stopping a child) is not cut short.

A stop that cannot happen in Python is bounded too: a writer blocked on a full pipe whose reader
stopped reading, a C extension computing, an import. A monitor thread, woken by the signal
itself (`signal.set_wakeup_fd`: the C-level handler writes the signal number to a pipe, even
while the main thread never returns to Python), acts on the clock: GRACE_S after the first
signal it interrupts the main thread's blocking call (SIGUSR2, raising Interrupted as a second
signal would: everything is abandoned), and HARD_S after it ends the process itself: child
processes killed, temporary outputs removed, one line on stderr, os._exit.
"""

from __future__ import annotations

import contextlib
import os
import select
import signal
import sys
import threading
import time

SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
NUDGE = signal.SIGUSR2  # the monitor's "grace is over" to the main thread
GRACE_S = 1.0  # a first signal's stop after the current frame: enough to end an output properly
HARD_S = 1.7  # then the process ends whatever it is doing (the rule: within 2 s)
COOPERATIVE_MESSAGE = "stopping after the current frame (again to abandon)"
RAISE_AGAIN = b"\0"  # to the monitor: an Interrupted was swallowed, nudge again (not a signal)


class Interrupted(KeyboardInterrupt):
    def __init__(self, signum: int = signal.SIGINT):
        super().__init__(signum)
        self.signum = signum


class _State:
    signum: int | None = None  # the first signal's number
    count = 0  # signals handled
    cooperative = 0
    message = COOPERATIVE_MESSAGE
    raised = False  # Interrupted was raised: unwinding
    exiting = False  # the command has ended: a signal now ends the process at once


state = _State()
_monitor: dict = {}


def requested() -> bool:
    """True once a signal asked the running command to stop."""
    return state.signum is not None


def exit_code(signum: int | None) -> int:
    return 128 + int(signum or signal.SIGINT)


def name(signum: int | None) -> str:
    return signal.Signals(signum or signal.SIGINT).name


def _raise(signum: int):
    state.raised = True
    raise Interrupted(signum)


def _handle(signum, frame):
    first = state.count == 0
    state.count += 1
    if state.signum is None:
        state.signum = signum
    if state.exiting:
        os._exit(exit_code(state.signum))
    if state.raised:
        return
    if state.cooperative and first:
        from kinfuse.cli import console

        console.warn(f"{name(signum)}: {state.message}")
        return
    _raise(state.signum)


def _nudged(signum, frame):
    """The monitor's SIGUSR2: the first signal's grace time is over."""
    if state.exiting:
        os._exit(exit_code(state.signum))
    if state.signum is not None and not state.raised:
        _raise(state.signum)


def install() -> None:
    """Route SIGINT, SIGTERM and SIGHUP through `_handle` and start the monitor (main thread
    only, as Python requires)."""
    state.signum, state.count, state.raised, state.exiting = None, 0, False, False
    if threading.current_thread() is not threading.main_thread():
        return
    if "thread" not in _monitor:  # first: a signal while a thread starts (it waits on an
        # Event) must not raise there; until the handlers below, the early one ends the process
        r, w = os.pipe2(os.O_NONBLOCK | os.O_CLOEXEC)
        _monitor.update(read=r, write=w, main=threading.main_thread().ident)
        _monitor["thread"] = threading.Thread(target=_watch, args=(r,), name="kinfuse-signals",
                                              daemon=True)
        _monitor["thread"].start()
        signal.set_wakeup_fd(w, warn_on_full_buffer=False)
    if not _monitor.get("hooked"):
        _monitor.update(hooked=True, unraisable=sys.unraisablehook)
        sys.unraisablehook = _unraisable
    signal.signal(NUDGE, _nudged)
    for s in SIGNALS:
        signal.signal(s, _handle)


def _unraisable(args) -> None:
    """An Interrupted raised where Python cannot propagate it (a weakref callback of the import
    machinery, a __del__) is printed as "Exception ignored" and swallowed: not printed here, and
    raised again at once, from where it can propagate (the NUDGE handler)."""
    if isinstance(args.exc_value, Interrupted) and not state.exiting:
        state.raised = False
        with contextlib.suppress(OSError, ValueError, KeyError):
            os.write(_monitor["write"], RAISE_AGAIN)  # the monitor nudges the main thread
        return
    _monitor["unraisable"](args)


def _watch(fd: int) -> None:
    """The monitor thread: the clock from the first signal (see the module docstring)."""
    first = first_at = None
    nudged = False
    wanted = {int(s) for s in SIGNALS}
    while True:
        timeout = None
        if first_at is not None:
            timeout = max(0.0, (first_at + (HARD_S if nudged else GRACE_S)) - time.monotonic())
        try:
            ready, _, _ = select.select([fd], [], [], timeout)
        except (OSError, ValueError):
            return
        if ready:
            try:
                data = os.read(fd, 64)
            except BlockingIOError:
                data = b"x"
            except OSError:
                return
            if not data:
                return
            for b in data:
                if b in wanted and first_at is None:
                    first, first_at = b, time.monotonic()
            if RAISE_AGAIN[0] in data and not state.exiting:
                time.sleep(0.01)  # the main thread has left the place that swallowed it
                with contextlib.suppress(OSError, ValueError):
                    signal.pthread_kill(_monitor["main"], NUDGE)
        if first_at is None:
            continue
        elapsed = time.monotonic() - first_at
        if not nudged and elapsed >= GRACE_S:
            nudged = True
            if not state.exiting:
                with contextlib.suppress(OSError, ValueError):
                    signal.pthread_kill(_monitor["main"], NUDGE)
        if elapsed >= HARD_S:
            hard_exit(state.signum or first)


def hard_exit(signum: int) -> None:
    """End the process now: children killed, temporary outputs removed, one line, exit."""
    with contextlib.suppress(BaseException):
        cleanup()
    line = f"error: interrupted ({name(signum)}); abandoned\n".encode()
    with contextlib.suppress(BaseException):
        # stderr may be a pipe nobody reads: write only when it takes the line now
        if select.select([], [2], [], 0)[1]:
            os.write(2, line)
    os._exit(exit_code(signum))


def cleanup() -> None:
    """Unfinished outputs removed, if kinfuse.io.output is loaded (nothing is imported here:
    this runs at the last moment)."""
    for module, function in (("kinfuse.io.output", "abandon_all"),):
        m = sys.modules.get(module)
        if m is not None:
            with contextlib.suppress(Exception):
                getattr(m, function)()


def finish(code: int) -> None:
    """The end of a command that a signal stopped: whatever it left (a temporary output that
    an interrupt caught before its writer's `with`, a child) removed, stderr flushed, and the
    process ended without the interpreter's shutdown, which would flush stdout (maybe a pipe
    whose reader stopped: it would block) and reset the signal handlers (a signal in it would
    kill the process uncleanly)."""
    state.exiting = True
    with contextlib.suppress(BaseException):
        cleanup()
    with contextlib.suppress(BaseException):
        sys.stderr.flush()
    os._exit(code)


@contextlib.contextmanager
def cooperative(message: str = COOPERATIVE_MESSAGE):
    """Within: a first signal sets `requested()` instead of raising (and says `message`)."""
    state.cooperative += 1
    previous, state.message = state.message, message
    try:
        yield requested
    finally:
        state.cooperative -= 1
        state.message = previous
