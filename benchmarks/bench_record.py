"""`kinfuse record` throughput: the simulated rig's capture rate and the session writer's MB/s.

- Simulated capture rate: sensor-frames with depth (+IR, bodies, IMU) written per second of wall
  time, 2 sensors of the `paper` scene rendering depth on every frame, through record_session.
- Session writer end to end: a backend replaying prepared NFOV-unbinned depth + IR + bodies +
  IMU for 2 sensors as fast as it can; MB of session files on disk per second. A live 2-device
  rig at 30 fps produces 2 x 30 x (depth + IR) = 88 MB/s, the target.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from kinfuse.record.backend import Backend, Capture, SensorSpec
from kinfuse.record.session import record_session
from kinfuse.skeleton import BodyFrame

DATA = Path(__file__).parent.parent / "tests" / "data"
FRAME_MB = 640 * 576 * 2 * 2 / 1e6  # depth + IR, NFOV unbinned


class _Replay(Backend):
    """Prepared captures for `sensors` sensors at 30 fps, as fast as the writer takes them."""

    name = "bench"

    def __init__(self, n_frames: int, sensors: int = 2):
        cal = (DATA / "calibration.json").read_bytes()
        self.sensors = [SensorSpec(f"s{i}", f"{i:012d}", cal, start_offset_usec=1_000_000)
                        for i in range(sensors)]
        rng = np.random.default_rng(0)
        self.depth = [rng.integers(500, 4000, (576, 640), dtype=np.uint16) for _ in range(3)]
        self.ir = [rng.integers(0, 2000, (576, 640), dtype=np.uint16) for _ in range(3)]
        pos = rng.normal(0, 300, (2, 32, 3)) + [0, 0, 2500]
        quat = np.tile([1.0, 0, 0, 0], (2, 32, 1))
        self.bodies = (np.array([1, 2]), pos, quat, np.full((2, 32), 2, np.uint8))
        self.n_frames = n_frames

    def captures(self, stop):
        ids, pos, quat, conf = self.bodies
        for k in range(self.n_frames):
            for i, s in enumerate(self.sensors):
                ts = 1_000_000 + k * 33_333 + 160 * i
                imu = np.zeros((53, 8))
                imu[:, 0] = imu[:, 4] = (ts + np.arange(53) * 625 - 33_000) * 1000.0
                imu[:, 3] = -9.81
                yield Capture(s.id, ts, self.depth[k % 3], self.ir[k % 3],
                              BodyFrame(ts, k, ids, pos, quat, conf), imu if k else None)


def _session_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def _writer_rate(tmp: Path, n: int, repeats: int) -> tuple[float, float]:
    rates, fps = [], []
    for r in range(repeats):
        out = tmp / f"w{r}"
        t0 = time.perf_counter()
        summary = record_session(_Replay(n), out)
        dt = time.perf_counter() - t0
        rates.append(_session_bytes(out) / 1e6 / dt)
        fps.append(sum(s["frames"] for s in summary.sensors.values()) / dt)
    return float(np.median(rates)), float(np.median(fps))


def _sim_rate(tmp: Path, seconds: float, repeats: int) -> tuple[float, float]:
    """(sensor-frames/s through record_session, the same scene without writing)."""
    from kinfuse.record.sim import SimBackend

    def backend():
        return SimBackend("paper", seed=0, sensors=2, seconds=seconds, depth=True, depth_fps=30.0)

    rates = []
    for r in range(repeats):
        t0 = time.perf_counter()
        summary = record_session(backend(), tmp / f"sim{r}")
        rates.append(sum(s["frames"] for s in summary.sensors.values()) / (time.perf_counter() - t0))
    t0 = time.perf_counter()
    with backend() as b:
        frames = sum(c.depth is not None for c in b.captures(lambda: False))
    return float(np.median(rates)), frames / (time.perf_counter() - t0)


def run(quick: bool = False) -> list[dict]:
    n = 30 if quick else 150
    repeats = 2 if quick else 3
    realtime_mb_s = 2 * 30 * FRAME_MB
    with tempfile.TemporaryDirectory() as tmp:
        mb_s, fps = _writer_rate(Path(tmp), n, repeats)
        rows = [
            {"name": f"session writer, 2 sensors depth+IR+bodies+IMU ({n} captures each)",
             "value": round(mb_s, 1), "unit": "MB/s",
             "target": f">= {realtime_mb_s:.0f} (2 live sensors at 30 fps)", "ok": mb_s >= realtime_mb_s,
             "note": f"that is {fps:.0f} sensor-frames/s; files in the system temp directory, "
                     "flushed per capture, fsync at close"},
        ]
        try:
            sim_fps, bare_fps = _sim_rate(Path(tmp), 0.5 if quick else 1.0, 1 if quick else 3)
        except ImportError:
            return rows
        share = max(0.0, 1 - sim_fps / bare_fps) * 100
        rows.append({"name": "simulated capture, 2 sensors with depth on every frame",
                     "value": round(sim_fps, 1), "unit": "sensor-frames/s", "target": ">= 5",
                     "ok": sim_fps >= 5,
                     "note": f"ray-cast depth + IR, body tracker model and IMU per frame, written "
                             f"through record_session (real time would be 60); the simulator alone "
                             f"ran {bare_fps:.1f}/s, so writing costs about {share:.0f} %"})
    return rows
