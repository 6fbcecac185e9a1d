"""A sink run in a forked child process: items go to it through a pipe, a batch at a time.

The counterpart of kinfuse.fuse.readahead at the end of a fuse of files: formatting and writing
the fused frames (orjson of ~1300 numbers a frame for a crowd, about a tenth of the fusing
process's work) happen in a child while this process fuses the next instants. The child owns
the output from the fork on: it writes every item, and on `finish()` commits the output
(kinfuse.io.output: nothing appears under the final name before that) and says so, or on
`abort()` (or when this process goes away) abandons it. An error in the child (a full disk, a
closed stdout) comes back as it was raised, at the next put or at finish. Like the reading
child, it ignores SIGINT/SIGTERM and ends with os._exit.

Items should be cheap to pickle: bytes and small lists (a numpy array pickles at ~5 us, its
bytes at well under one).
"""

from __future__ import annotations

import os
import pickle
import signal
import sys
from collections.abc import Callable

import numpy as np

from kinfuse.errors import KinfuseError
from kinfuse.fuse.readahead import child_error, error_message
from kinfuse.io.fused import FusedFrame

BATCH = 32  # items per message


class WriteBehind:
    """put(item) -> write(item) in a forked child; finish() -> commit() there (its error raised
    here); abort() -> abandon() there. After the fork the caller must not touch what the child
    owns (the output), and it must flush its buffers before it."""

    def __init__(self, write: Callable, commit: Callable, abandon: Callable):
        from multiprocessing import Pipe  # only runs that write behind pay its import

        self._conn, theirs = Pipe(duplex=True)
        self._batch: list = []
        self._pid = os.fork()
        if self._pid == 0:
            self._conn.close()
            _child(theirs, write, commit, abandon)
        theirs.close()

    def put(self, item) -> None:
        self._batch.append(item)
        if len(self._batch) == BATCH:
            self._send(("items", self._batch))
            self._batch = []

    def finish(self):
        """Everything put written and committed, or the child's error raised; returns what the
        child's commit() returned."""
        if self._batch:
            self._send(("items", self._batch))
            self._batch = []
        self._send(("commit", None))
        return self._answer()

    def abort(self) -> None:
        """The output abandoned (the child removes what it wrote); waits for that."""
        if not self._pid:
            return
        try:
            self._conn.send_bytes(pickle.dumps(("abandon", None)))
            self._conn.recv_bytes()  # the child abandons, then answers
        except (OSError, EOFError):  # it ended already (it abandons on its own errors)
            pass
        self._reap()

    def _send(self, message) -> None:
        if self._conn.poll():  # the child failed and said why
            self._answer()
        try:
            self._conn.send_bytes(pickle.dumps(message, protocol=5))
        except OSError:  # the child is gone: its answer says why, if it could send one
            self._answer()

    def _answer(self):
        try:
            kind, payload = pickle.loads(self._conn.recv_bytes())
        except (EOFError, OSError):
            self._reap()
            raise KinfuseError("fuse: the writing process ended unexpectedly (killed, or out "
                               "of memory?); nothing was kept") from None
        self._reap()
        if kind == "error":
            raise child_error(payload, "writing")
        return payload

    def _reap(self) -> None:
        if self._pid:
            self._conn.close()
            os.waitpid(self._pid, 0)
            self._pid = 0


def _child(conn, write, commit, abandon) -> None:
    code = 1
    try:
        for s in (signal.SIGINT, signal.SIGTERM):
            signal.signal(s, signal.SIG_IGN)
        sys.stderr = open(2, "w", closefd=False)  # as the reading child does
        while True:
            try:
                kind, payload = pickle.loads(conn.recv_bytes())
            except EOFError:  # the parent went away without a word
                abandon()
                break
            if kind == "items":
                for item in payload:
                    write(item)
                continue
            result = None
            if kind == "commit":
                result = commit()  # a writer's warnings (kinfuse.surfaces), or None
                code = 0
            else:
                abandon()
            conn.send_bytes(pickle.dumps(("ok", result)))
            break
    except BaseException as e:  # noqa: BLE001 - everything goes to the parent
        try:
            abandon()
        except BaseException:  # noqa: BLE001 - the first error is the one to report
            pass
        try:
            conn.send_bytes(error_message(e))
        except OSError:
            pass
    finally:
        os._exit(code)


class FusedWriterBehind:
    """A fused writer (kinfuse.io.fused: JSONL or MCAP) run in a forked child: the same calls,
    the same bytes out, while this process goes on fusing."""

    def __init__(self, writer):
        writer.out.file.flush()  # nothing of ours left in a buffer both processes hold
        self._behind = WriteBehind(lambda item: writer.write(_unpacked(item[0]), item[1]),
                                   writer.commit, writer.abandon)

    def write(self, frame: FusedFrame, inputs=None) -> None:
        self._behind.put((_packed(frame), inputs))

    def commit(self):
        return self._behind.finish()

    def abandon(self) -> None:
        self._behind.abort()


def _packed(f: FusedFrame) -> tuple:
    """A frame as bytes and lists (see the module doc)."""
    return (f.timestamp_usec, f.sources, *(_raw(a) for a in (
        f.ids, f.positions_mm, f.quat_wxyz, f.confidence, f.isolated, f.relabelled)))


def _raw(a: np.ndarray) -> tuple:
    return a.dtype.str, a.shape, a.tobytes()


def _unpacked(p: tuple) -> FusedFrame:
    t, sources, *raw = p
    ids, pos, quat, conf, isolated, relabelled = (np.frombuffer(b, dtype).reshape(shape)
                                                  for dtype, shape, b in raw)
    return FusedFrame(t, ids, pos, quat, conf, sources, isolated, relabelled)
