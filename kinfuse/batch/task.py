"""One session of a batch, run inside a worker's process: calibrate (or copy the given
extrinsics), fuse, write summary.json last. Never raises: the result says ok or failed, and
whether a retry could help (bad input never: it would fail the same way)."""

from __future__ import annotations

import shutil
import time
import traceback
from pathlib import Path

import orjson

from kinfuse.batch.plan import EXTRINSICS, SUMMARY, SessionTask
from kinfuse.errors import KinfuseError
from kinfuse.io.output import PARTIAL, Output


def run_task(task: SessionTask) -> dict:
    """{"status": "ok" | "failed", "error": one line or None, "retryable": bool, ...figures}."""
    t0 = time.perf_counter()
    try:
        return _run(task, t0)
    except KinfuseError as e:
        return _failed(task, t0, " ".join(str(e).split()), retryable=False)
    except MemoryError:
        return _failed(task, t0, "ran out of memory", retryable=True)
    except Exception as e:  # a bug or the machine, not the input: worth another worker
        where = traceback.extract_tb(e.__traceback__)[-1]
        return _failed(task, t0, f"{type(e).__name__}: {e} ({Path(where.filename).name}:"
                       f"{where.lineno})", retryable=True)


def _run(task: SessionTask, t0: float) -> dict:
    out = Path(task.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    # An older summary would vouch for outputs this run is about to replace; the temporary
    # files of a run that was killed (SIGKILL leaves no time to remove them) are not results.
    (out / SUMMARY).unlink(missing_ok=True)
    for stale in out.glob(".*" + PARTIAL):
        stale.unlink(missing_ok=True)
    figures = {"calibration": _calibrate(task, out), "fuse": _fuse(task, out)}
    summary = {"kinfuse": "batch-session", "version": 1, "name": task.name,
               "input": task.input, "key": task.key, "status": "ok", "error": None,
               "outputs": [EXTRINSICS, task.fused_name, SUMMARY], **figures,
               "seconds": round(time.perf_counter() - t0, 3)}
    # numpy scalars in the figures become plain numbers (they also cross to the parent)
    data = orjson.dumps(summary, option=orjson.OPT_INDENT_2 | orjson.OPT_SERIALIZE_NUMPY)
    with Output(out / SUMMARY) as f:  # written last: its presence says the rest is whole
        f.write(data + b"\n")
    return orjson.loads(data)


def _failed(task: SessionTask, t0: float, error: str, retryable: bool) -> dict:
    return {"name": task.name, "input": task.input, "status": "failed", "error": error,
            "retryable": retryable, "seconds": round(time.perf_counter() - t0, 3)}


def _calibrate(task: SessionTask, out: Path) -> dict:
    if task.extrinsics is not None:
        with Output(out / EXTRINSICS) as f, open(task.extrinsics, "rb") as src:
            shutil.copyfileobj(src, f)
        return {"method": "given", "extrinsics": task.extrinsics}
    from kinfuse.calibrate import calibrate

    result = calibrate([task.input], method=task.method, output=out / EXTRINSICS)
    ext = result.extrinsics
    per_sensor = {}
    for s in ext.sensors:
        d = ext.diagnostics.get(s, {})
        per_sensor[s] = {k: d[k] for k in ("method", "residual_rms_mm", "frames_used",
                                            "sigma_trans_mm", "sigma_rot_deg") if k in d}
    loops = result.loop_closure
    return {"method": result.method, "reference": result.reference, "sensors": per_sensor,
            "loop_closure_worst_deg": max((e["rot_deg"] for e in loops), default=None),
            "loop_closure_worst_mm": max((e["trans_mm"] for e in loops), default=None),
            "warnings": list(result.warnings), "seconds": round(result.seconds, 3)}


def _fuse(task: SessionTask, out: Path) -> dict:
    from kinfuse.fuse import fuse_streams

    # fuse runs in this process (a Dask worker's or a batch child's): it forks nothing
    s = fuse_streams(list(task.streams), out / EXTRINSICS, str(out / task.fused_name),
                     **task.fuse_options)
    return {"frames": s.frames, "people": s.people, "person_frames": s.person_frames,
            "duration_s": round(s.duration_s, 3),
            "multi_source_person_frames": s.multi_source_person_frames,
            "flip_repaired_bodies": s.relabelled_bodies, "held_bodies": s.held_bodies,
            "revived": s.revived, "warnings": list(s.warnings)}
