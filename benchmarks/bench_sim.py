"""The simulated rig: capture rate with depth, depth rendering and body-frame cost.

- Sensor-frames/s written with depth: `paper`, 2 sensors, depth + IR on every frame, through
  record_session into a temporary directory (MKV + body JSONL + truth), and the same without
  writing (the simulator alone).
- One depth + IR render of one sensor (640x576 rays into room + people), median ms.
- The same on the `exercise` scene with the realistic depth model (multipath, mixed flying
  pixels), against the basic model on the same frame in the same run (ratio).
- One 30 Hz master frame of the `crowd` scene without depth (8 people, 3 sensors: motion, gait,
  meshes, occlusion rays, tracker model), median ms; real time is 33 ms.
- The default `paper` session (depth at 2 fps) written to disk: simulated seconds per second.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np


def _median_rate(fn, repeats: int) -> float:
    return float(np.median([fn() for _ in range(repeats)]))


def _written(tmp: Path, seconds: float, depth_fps: float, tag: str) -> tuple[float, int, float]:
    """(wall seconds, depth sensor-frames, simulated seconds) of one recorded session."""
    from kinfuse.record.session import record_session
    from kinfuse.record.sim import SimBackend

    t0 = time.perf_counter()
    summary = record_session(SimBackend("paper", seed=0, seconds=seconds, depth_fps=depth_fps),
                             tmp / tag)
    dt = time.perf_counter() - t0
    return dt, sum(s["frames"] for s in summary.sensors.values()), seconds


def _generated(seconds: float) -> float:
    from kinfuse.record.sim import SimBackend

    b = SimBackend("paper", seed=0, seconds=seconds, depth_fps=30.0)
    t0 = time.perf_counter()
    n = sum(c.depth is not None for c in b.captures(lambda: False))
    return n / (time.perf_counter() - t0)


def _render_ms(repeats: int) -> float:
    from kinfuse.record.sim.backend import SimBackend
    from kinfuse.record.sim.body import BodyShapes, meshes, pose
    from kinfuse.record.sim.depth import render
    from kinfuse.record.sim.scene import raycaster
    from kinfuse.record.sim.walkers import Crowd

    b = SimBackend("crowd", seed=0, seconds=1, depth=False)
    setup = b.setup
    shapes = BodyShapes.draw([p.height_mm for p in setup.people], np.random.default_rng(0))
    crowd = Crowd(setup.room, setup.people, np.random.default_rng(0), stride_mm=shapes.stride_mm)
    state = crowd.step()
    joints = pose(state, shapes)
    scene = raycaster(setup.room.mesh(), *meshes(joints, state.heading_rad, shapes))
    sensor, rng = b.rig[0], np.random.default_rng(0)
    render(scene, sensor, rng)  # warm: ray table, BVH
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        render(scene, sensor, rng)
        times.append(time.perf_counter() - t0)
    return 1000 * float(np.median(times))


def _render_realistic_ms(repeats: int) -> tuple[float, float]:
    """(realistic, basic) median ms of one depth + IR render of the exercise scene."""
    from kinfuse.record.sim.backend import SimBackend
    from kinfuse.record.sim.body import BodyShapes, meshes, pose
    from kinfuse.record.sim.depth import DepthModel, render
    from kinfuse.record.sim.scene import raycaster
    from kinfuse.record.sim.walkers import Crowd

    b = SimBackend("exercise", seed=0, seconds=1, depth=False)
    setup = b.setup
    shapes = BodyShapes.draw([p.height_mm for p in setup.people], np.random.default_rng(0))
    crowd = Crowd(setup.room, setup.people, np.random.default_rng(0), stride_mm=shapes.stride_mm)
    state = crowd.step()
    scene = raycaster(setup.room.mesh(), *meshes(pose(state, shapes), state.heading_rad, shapes))
    sensor = b.rig[0]
    out = []
    for model in (DepthModel.realistic(), DepthModel()):
        rng, extra = np.random.default_rng(0), np.random.default_rng(1)
        render(scene, sensor, rng, model, True, setup.room, extra)  # warm
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            render(scene, sensor, rng, model, True, setup.room, extra)
            times.append(time.perf_counter() - t0)
        out.append(1000 * float(np.median(times)))
    return out[0], out[1]


def _body_frame_ms(seconds: float) -> float:
    from kinfuse.record.sim import SimBackend

    b = SimBackend("crowd", seed=0, seconds=seconds, depth=False)
    frames = b.frames()
    next(frames)  # warm
    times = []
    while True:
        t0 = time.perf_counter()
        if next(frames, None) is None:
            break
        times.append(time.perf_counter() - t0)
    return 1000 * float(np.median(times))


def run(quick: bool = False) -> list[dict]:
    repeats = 2 if quick else 3
    seconds = 1.0 if quick else 2.0
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        runs = [_written(tmp, seconds, 30.0, f"w{r}") for r in range(repeats)]
        written = float(np.median([n / dt for dt, n, _ in runs]))
        default_s = 4.0 if quick else 10.0
        dt, n_default, _ = _written(tmp, default_s, 2.0, "default")
    generated = _median_rate(lambda: _generated(seconds), repeats)
    render_ms = _render_ms(5 if quick else 15)
    body_ms = _body_frame_ms(1.0 if quick else 3.0)
    real_ms, basic_ms = _render_realistic_ms(5 if quick else 15)
    realtime = default_s / dt
    return [
        {"name": "sim capture rate written, 2 sensors, depth+IR every frame", "value":
            round(written, 1), "unit": "sensor-frames/s", "target": ">= 5", "ok": written >= 5,
         "note": "paper scene through record_session (MKV depth+IR+IMU, bodies JSONL, truth) "
                 "into the system temp directory"},
        {"name": "sim capture rate, not written", "value": round(generated, 1),
         "unit": "sensor-frames/s", "target": ">= 8", "ok": generated >= 8},
        {"name": "depth + IR render, one sensor (crowd scene)", "value": round(render_ms, 1),
         "unit": "ms", "target": "<= 100", "ok": render_ms <= 100},
        {"name": "depth + IR render, one sensor, realistic model (exercise scene)",
         "value": round(real_ms, 1), "unit": "ms", "target": "<= 3x the basic model",
         "ok": real_ms <= 3 * basic_ms,
         "note": f"basic model on the same frame in the same run: {basic_ms:.1f} ms "
                 f"(x{real_ms / basic_ms:.2f}); multipath and mixed flying pixels"},
        {"name": "body frame, crowd (3 sensors, 8 people, no depth)", "value": round(body_ms, 1),
         "unit": "ms", "target": "<= 33 (real time)", "ok": body_ms <= 33},
        {"name": f"default paper session written ({default_s:.0f} s, depth 2 fps)",
         "value": round(realtime, 2), "unit": "x real time", "target": ">= 1", "ok": realtime >= 1,
         "note": f"{n_default} depth sensor-frames and {int(default_s * 30 * 2)} body "
                 "sensor-frames"},
    ]


if __name__ == "__main__":
    for row in run(quick=True):
        print(row)
