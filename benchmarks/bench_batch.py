"""`kinfuse batch` against what a user does without it: the same sessions one after another
(`kinfuse calibrate` then `kinfuse fuse` per session, as a shell loop would), and the Dask path
against local processes.

Full run: 16 simulated sessions of 60 s (2 sensors, 2 people walking, body streams only,
calibrated from the skeletons); the quick run 2 sessions of 20 s. Every figure is the wall clock
of real commands, start-up included, measured in this one run:
- batch on 2 local workers / the sequential loop (target <= 0.6 on 2 CPUs);
- the Dask path (a LocalCluster of 2 single-threaded worker processes on 127.0.0.1, started
  before the clock) against local processes: wall time and its difference per task;
- a rerun with nothing changed / the first run (target < 0.2).
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.bench_startup import _env, kinfuse


def _wall(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, env=_env(), check=True, capture_output=True)
    return time.perf_counter() - t0


def _sessions(root: Path, n: int, seconds: float) -> list[Path]:
    root.mkdir(parents=True, exist_ok=True)  # record makes the session directory, not parents
    out = []
    for k in range(n):
        path = root / f"session{k:02d}"
        subprocess.run(kinfuse("-q", "record", "--device", "sim", "--scene", "paper",
                               "--people", 2, "-s", seconds, "--seed", k, "--no-depth",
                               "--no-ir", "-o", path),
                       env=_env(), check=True, capture_output=True)
        out.append(path)
    return out


def _sequential(sessions: list[Path], out: Path) -> float:
    t0 = time.perf_counter()
    for s in sessions:
        d = out / s.name
        d.mkdir(parents=True)
        subprocess.run(kinfuse("-q", "calibrate", s, "-o", d / "extrinsics.json", "--method",
                               "skeleton"), env=_env(), check=True, capture_output=True)
        subprocess.run(kinfuse("-q", "fuse", *sorted(s.glob("*.bodies.jsonl")), "-e",
                               d / "extrinsics.json", "-o", d / "fused.jsonl"),
                       env=_env(), check=True, capture_output=True)
    return time.perf_counter() - t0


def _dask_wall(sessions: list[Path], out: Path) -> float | None:
    try:
        from distributed import LocalCluster
    except ImportError:
        return None
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster:
        return _wall(kinfuse("-q", "batch", *sessions, "-o", out, "--calibrate", "skeleton",
                             "--dask", cluster.scheduler_address))


def run(quick: bool = True) -> list[dict]:
    n, seconds = (2, 20.0) if quick else (16, 60.0)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        sessions = _sessions(tmp / "in", n, seconds)
        sequential = _sequential(sessions, tmp / "seq")
        batch_cmd = kinfuse("-q", "batch", *sessions, "-o", tmp / "batch", "--calibrate",
                            "skeleton", "-j", 2)
        local = _wall(batch_cmd)
        rerun = _wall(batch_cmd)
        same = all((tmp / "batch" / s.name / "fused.jsonl").read_bytes()
                   == (tmp / "seq" / s.name / "fused.jsonl").read_bytes() for s in sessions)
        on_dask = _dask_wall(sessions, tmp / "dask")
    what = f"{n} sessions of {seconds:g} s (2 sensors, 2 people, skeleton calibration)"
    rows = [
        {"name": f"sequential calibrate + fuse, {what}", "value": round(sequential, 1),
         "unit": "s"},
        {"name": "batch, 2 local workers", "value": round(local, 1), "unit": "s",
         "note": "fused outputs byte-identical to the sequential commands' "
                 f"({'yes' if same else 'NO'})"},
        {"name": "batch / sequential", "value": round(local / sequential, 3), "unit": "x",
         "target": "<= 0.6", "ok": local / sequential <= 0.6},
        {"name": "rerun with nothing changed / first run", "value": round(rerun / local, 3),
         "unit": "x", "target": "< 0.2", "ok": rerun / local < 0.2},
    ]
    if on_dask is not None:
        rows += [
            {"name": "batch on Dask (LocalCluster, 2 worker processes)",
             "value": round(on_dask, 1), "unit": "s"},
            {"name": "Dask overhead per task against local processes",
             "value": round((on_dask - local) / n, 2), "unit": "s",
             "note": "(Dask wall - local wall) / sessions; the cluster is started before the "
                     "clock, the client's connection is inside it"},
        ]
    return rows


if __name__ == "__main__":
    for row in run(quick="--full" not in sys.argv):
        print(row)
