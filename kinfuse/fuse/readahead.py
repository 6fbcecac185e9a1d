"""A generator run in a forked child process: its items come through a pipe, a batch at a time.

A fuse of files is parts that need not share a core: reading (parsing, time alignment, the
world transform, the body filter; about a third of the work), fusing (matching, flip repair,
merging) and writing (kinfuse.fuse.writebehind). On two cores, the child reads while this
process fuses (benchmarks/bench_startup: the 5-minute crowd's wall clock). The output is the same byte for
byte: the child runs the very code the sequential path runs, on the same inputs, and pickling
numpy arrays is lossless.

The child is forked, so it inherits the opened streams and whatever was read ahead of time.
It ends with os._exit (never flushing buffers it inherited, such as the output's), ignores
SIGINT/SIGTERM (the parent decides when to stop and closes the pipe), and sends with each
batch `final()` (what the parent needs of the child's objects, such as counts), or its error.
The pipe's buffer bounds memory: the child waits while the parent is behind.
"""

from __future__ import annotations

import os
import pickle
import signal
import sys
import traceback
from collections.abc import Callable, Iterator

from kinfuse.errors import KinfuseError

BATCH = 32  # items per message: a pipe write and a pickle per batch, not per item


def worth_a_process(input_bytes: int) -> bool:
    """Whether a second process pays: at least two CPUs for this process, and enough input that
    the fork (a few ms) is small beside the reading it moves (about 10 MB/s of body JSONL)."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cpus = os.cpu_count() or 1
    return cpus >= 2 and input_bytes >= 4_000_000 and hasattr(os, "fork")


class ReadAhead:
    """Iterate `produce()` in a forked child: `for item in ReadAhead(...)` yields its items in
    order; `final` holds what `final()` returned in the child after the batch last received
    (after the last item: at the end). Raises the
    child's error (a KinfuseError as it was raised; anything else with the child's traceback
    as a note). `batch` items go in one message. Use as a context manager: leaving it stops
    the child."""

    def __init__(self, produce: Callable[[], Iterator], final: Callable[[], object],
                 batch: int = BATCH):
        from multiprocessing import Pipe  # only runs that read ahead pay its import

        self.final = None
        self._recv, send = Pipe(duplex=False)
        self._pid = os.fork()
        if self._pid == 0:  # the child
            self._recv.close()
            _child(send, produce, final, batch)
        send.close()

    def __iter__(self):
        while True:
            try:
                kind, payload = pickle.loads(self._recv.recv_bytes())
            except EOFError:
                raise KinfuseError("fuse: the reading process ended unexpectedly "
                                   "(killed, or out of memory?)") from None
            if kind == "items":
                items, self.final = payload
                yield from items
            elif kind == "end":
                self.final = payload
                return
            else:
                raise child_error(payload, "reading")

    def close(self) -> None:
        if self._pid:
            self._recv.close()  # a child still sending gets a broken pipe and exits
            try:
                os.kill(self._pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            os.waitpid(self._pid, 0)
            self._pid = 0

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _child(send, produce, final, size: int) -> None:
    code = 0
    try:
        for s in (signal.SIGINT, signal.SIGTERM):
            signal.signal(s, signal.SIG_IGN)
        # A thread of the parent (the progress display) may hold sys.stderr's lock at the fork
        # and did not come along: warnings go to a stderr of our own.
        sys.stderr = open(2, "w", closefd=False)
        batch = []
        for item in produce():
            batch.append(item)
            if len(batch) == size:
                send.send_bytes(pickle.dumps(("items", (batch, final())), protocol=5))
                batch = []
        if batch:
            send.send_bytes(pickle.dumps(("items", (batch, final())), protocol=5))
        send.send_bytes(pickle.dumps(("end", final()), protocol=5))
    except BrokenPipeError:  # the parent stopped reading
        code = 1
    except BaseException as e:  # noqa: BLE001 - everything goes to the parent
        code = 1
        try:
            send.send_bytes(error_message(e))
        except OSError:
            pass
    finally:
        os._exit(code)


def error_message(e: BaseException) -> bytes:
    """The message a child sends its parent about its error: the error and its traceback (its
    text as a KinfuseError where the error cannot be pickled)."""
    try:
        return pickle.dumps(("error", (e, traceback.format_exc())), protocol=5)
    except Exception:
        return pickle.dumps(("error", (KinfuseError(f"{type(e).__name__}: {e}"),
                                       traceback.format_exc())), protocol=5)


def child_error(payload, what: str) -> BaseException:
    """The error of an error_message to raise in the parent: a KinfuseError or OSError as it
    was raised (its one line is the user's message), anything else (a bug) with the child's
    traceback as a note."""
    error, child_traceback = payload
    if not isinstance(error, (KinfuseError, OSError)):
        error.add_note(f"in the {what} process:\n{child_traceback}")
    return error
