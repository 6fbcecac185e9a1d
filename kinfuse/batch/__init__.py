"""`kinfuse batch`: calibrate and fuse many session directories, on local processes or Dask.

plan (which sessions, their names, hashes, what is already done) -> task (one session, run in a
worker's process) -> local or dask (who runs the tasks, retries) -> record (batch.json).
"""

from kinfuse.batch.plan import BatchPlan, SessionTask, plan_batch
from kinfuse.batch.run import run_batch
from kinfuse.io.batch_doc import BATCH_FILE, read_batch

__all__ = ["BATCH_FILE", "BatchPlan", "SessionTask", "plan_batch", "read_batch", "run_batch"]
