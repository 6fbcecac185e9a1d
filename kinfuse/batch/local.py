"""Local runner: each session in a process of its own, at most `workers` at once.

A process per session (not a pool) so that a session that kills its process (the kernel's OOM
killer, a crash in a native library) is known by name and retried alone, while the others go
on; forked from a forkserver that has imported numpy, scipy, PyAV and kinfuse once, so
a session starts in milliseconds instead of paying the imports again."""

from __future__ import annotations

import multiprocessing
import os
import signal
from collections import deque
from multiprocessing.connection import wait

from kinfuse.batch.task import run_task

# What every session imports (calibrate's solver, the MKV and body stream readers): imported
# once in the forkserver, not again in each session's process (about 1 s of a 2.4-s session)
PRELOAD = ["numpy", "scipy.optimize", "av", "simdjson", "kinfuse.batch.task",
           "kinfuse.calibrate.api", "kinfuse.fuse.pipeline", "kinfuse.io.bodies_jsonl",
           "kinfuse.io.mkv"]
POLL_S = 0.2  # how often stop() is asked while sessions run


def default_workers() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


class _Stopped(BaseException):
    """The parent's SIGTERM: unwinds the task, so that its outputs' context managers remove
    their temporary files (the default action killed the worker and left `.partial` files)."""


def _stopped(signum, frame):
    raise _Stopped()


def _child(conn, task) -> None:
    # Ctrl-C (and a terminal's SIGHUP) reach the whole process group: the parent decides, and
    # stops us with SIGTERM.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGHUP, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _stopped)
    try:
        result = run_task(task)
    except _Stopped:
        os._exit(128 + signal.SIGTERM)
    try:
        conn.send(result)
        conn.close()
    except (_Stopped, OSError):  # the parent stopped (a signal) and no longer listens
        os._exit(1)


def run_local(tasks, workers, retry, finished, running, stop) -> None:
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(PRELOAD)
    workers = max(1, workers or default_workers())
    pending = deque((t, 0) for t in tasks)
    live: dict = {}  # result connection -> (process, task, attempt)
    try:
        while pending or live:
            while pending and len(live) < workers:
                task, attempt = pending.popleft()
                recv, send = ctx.Pipe(duplex=False)
                proc = ctx.Process(target=_child, args=(send, task), daemon=True,
                                   name=f"kinfuse-batch {task.name}")
                proc.start()
                send.close()  # ours closed: the child's end closing is EOF on recv
                live[recv] = (proc, task, attempt)
            running(len(live))
            for conn in wait(list(live), timeout=POLL_S):
                proc, task, attempt = live.pop(conn)
                try:
                    result = conn.recv()
                except (EOFError, OSError):
                    result = None
                conn.close()
                proc.join()
                if result is None:
                    result = {"name": task.name, "input": task.input, "status": "failed",
                              "error": f"its worker process ended ({_how(proc.exitcode)})",
                              "retryable": True}
                if result["status"] == "failed" and result.get("retryable") and attempt < retry:
                    pending.append((task, attempt + 1))
                    continue
                result["attempts"] = attempt + 1
                finished(task.name, result)
            if stop is not None and stop():
                return
    finally:
        for proc, _, _ in live.values():
            proc.terminate()
        for conn, (proc, _, _) in live.items():
            proc.join()
            conn.close()
        running(0)


def _how(exitcode) -> str:
    if exitcode is not None and exitcode < 0:
        try:
            return f"killed by {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"killed by signal {-exitcode}"
    return f"exit status {exitcode}"
