"""MKV writer throughput (MB/s) and reader depth-frame rate, NFOV unbinned depth + IR + IMU.

Real time for one sensor at 30 fps is 30 x (depth + IR) = 44 MB/s; the writer target leaves room
for two sensors recorded from one process."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from kinfuse.io.mkv import MkvReader
from kinfuse.io.mkv_writer import MkvWriter

DATA = Path(__file__).parent.parent / "tests" / "data"
REALTIME_MB_S = 30 * 2 * 640 * 576 * 2 / 1e6


def _write(path: Path, depth, ir, n: int) -> tuple[float, int]:
    cal = (DATA / "calibration.json").read_bytes()
    imu = np.zeros((53, 8))  # ~1.6 kHz IMU: 53 samples per 33 ms capture
    imu[:, 1:4] = [0.1, -9.8, 0.2]
    t0 = time.perf_counter()
    with MkvWriter(path, cal, "000000000001") as w:
        for i in range(n):
            ts = 1000 + i * 33_333
            w.write_capture(ts, depth[i % len(depth)], ir[i % len(ir)])
            imu[:, 0] = imu[:, 4] = (ts + np.arange(53) * 625) * 1000.0
            w.write_imu(imu)
    return time.perf_counter() - t0, w.bytes_written


def run(quick: bool = False) -> list[dict]:
    n = 30 if quick else 150
    repeats = 2 if quick else 3
    rng = np.random.default_rng(0)
    depth = [rng.integers(0, 4000, (576, 640), dtype=np.uint16) for _ in range(4)]
    ir = [rng.integers(0, 2000, (576, 640), dtype=np.uint16) for _ in range(4)]
    write_rates, read_rates = [], []
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mkv"
        for _ in range(repeats):
            seconds, nbytes = _write(path, depth, ir, n)
            write_rates.append(nbytes / 1e6 / seconds)
            t0 = time.perf_counter()
            with MkvReader(path) as r:
                count = sum(1 for _ in r.depth_frames())
            read_rates.append(count / (time.perf_counter() - t0))
            path.unlink()
    write_mb_s = float(np.median(write_rates))
    read_fps = float(np.median(read_rates))
    return [
        {"name": f"MkvWriter depth+IR+IMU ({n} captures)", "value": round(write_mb_s, 1),
         "unit": "MB/s", "target": f">= {2 * REALTIME_MB_S:.0f} (2 sensors real time)",
         "ok": write_mb_s >= 2 * REALTIME_MB_S,
         "note": f"one sensor at 30 fps NFOV unbinned depth + IR is {REALTIME_MB_S:.0f} MB/s; "
                 "written to the system temp directory, flushed per capture, fsync at close"},
        {"name": "MkvReader depth frames (open + scan + decode)", "value": round(read_fps, 0),
         "unit": "frames/s", "target": ">= 30", "ok": read_fps >= 30},
    ]
