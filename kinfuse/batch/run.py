"""run_batch: hand the plan's tasks to local processes or a Dask scheduler, retry what a lost
worker took down, and keep batch.json up to date."""

from __future__ import annotations

from collections.abc import Callable

from kinfuse.batch.plan import BatchPlan
from kinfuse.io.batch_doc import write_batch


def run_batch(plan: BatchPlan, workers: int | None = None, dask: str | None = None,
              retry: int = 0, progress: Callable | None = None,
              stop: Callable[[], bool] | None = None) -> dict[str, dict]:
    """Run every task of `plan`; returns {name: result} for every session (skipped ones too)
    in the order given. progress(counts) gets {"done", "failed", "running", "total"}.
    `retry`: how often a session is tried again after a lost worker or an unexpected error
    (bad input is never retried). `stop()` ends the batch early (the local runner stops its
    processes; Dask's tasks are cancelled); batch.json then holds what finished."""
    plan.out_dir.mkdir(parents=True, exist_ok=True)
    order = [t.name for t in plan.tasks] + list(plan.skipped)
    results: dict[str, dict] = {n: {**s, "status": "skipped"} for n, s in plan.skipped.items()}
    counts = {"done": len(results), "failed": 0, "running": 0, "total": len(order)}
    report = progress or (lambda counts: None)

    def finished(name: str, result: dict) -> None:
        result.pop("retryable", None)
        results[name] = result
        counts["done"] += 1
        counts["failed"] += result["status"] == "failed"
        write_batch(plan.out_dir, {n: results[n] for n in order if n in results})
        report(dict(counts))

    def running(n: int) -> None:
        counts["running"] = n
        report(dict(counts))

    report(dict(counts))
    if plan.tasks:
        if dask is not None:
            from kinfuse.batch.on_dask import run_on_dask

            run_on_dask(plan.tasks, dask, retry, finished, running, stop)
        else:
            from kinfuse.batch.local import run_local

            run_local(plan.tasks, workers, retry, finished, running, stop)
    write_batch(plan.out_dir, {n: results[n] for n in order if n in results})
    return {n: results[n] for n in order if n in results}
