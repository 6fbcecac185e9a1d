"""Dask runner: the same tasks on a dask.distributed scheduler (`pip install kinfuse[cluster]`).

Each task runs run_task inside a worker's process; paths must be ones every worker sees. Dask
itself re-runs a task whose worker was lost (up to its `distributed.scheduler.allowed-failures`);
`retry` adds attempts on top, for a task that raised or came back retryable."""

from __future__ import annotations

import uuid

from kinfuse.batch.task import run_task
from kinfuse.errors import KinfuseError, UsageError


def _client(address: str):
    try:
        from distributed import Client
    except ImportError:
        raise UsageError("--dask needs dask.distributed: pip install 'kinfuse[cluster]'") from None
    try:
        return Client(address, timeout=10, set_as_default=False)
    except (OSError, TimeoutError) as e:
        raise KinfuseError(f"--dask {address}: cannot reach the scheduler ({e})") from None


def run_on_dask(tasks, address, retry, finished, running, stop) -> None:
    from distributed import as_completed

    run = uuid.uuid4().hex[:8]
    with _client(address) as client:
        def submit(task, attempt):
            return client.submit(run_task, task, pure=False,
                                 key=f"kinfuse-batch-{run}-{task.name}-{attempt}")

        futures = {submit(t, 0): (t, 0) for t in tasks}
        queue = as_completed(list(futures), loop=client.loop)
        running(len(futures))
        try:
            for future in queue:
                task, attempt = futures.pop(future)
                if future.status == "finished":
                    result = future.result()
                else:
                    error = future.exception()
                    result = {"name": task.name, "input": task.input, "status": "failed",
                              "error": " ".join(f"{type(error).__name__}: {error}".split()),
                              "retryable": True}
                if result["status"] == "failed" and result.get("retryable") and attempt < retry:
                    again = submit(task, attempt + 1)
                    futures[again] = (task, attempt + 1)
                    queue.add(again)
                else:
                    result["attempts"] = attempt + 1
                    finished(task.name, result)
                running(len(futures))
                if stop is not None and stop():
                    break
        finally:
            client.cancel(list(futures))
            running(0)
