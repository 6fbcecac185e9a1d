"""The live bridges of one fuse run (--osc, --lsl) as one fused-frame sink, paced for files.

`Bridges(...)` checks the options at once (a bad host or port, a missing pylsl: before anything
is fused); `open(sensor_to_world, joint_set)` is the sink factory a fuse run calls (files:
kinfuse.io.sink.SinkTee at the first frame; live: the live fuser's sink_factory), returning a
sink that sends every frame to every bridge. With `speed` (file inputs) it first waits for the
frame's time: frames go out at their timestamps from the first frame on, `speed` times as fast
(0: as fast as possible), as a live rig would deliver them, so that an app can be fed a
recording. The waits are in steps of at most 0.1 s that poll `stop()` (Ctrl-C ends a replay at
once); a jump of more than REBASE_USEC between two output frames (fuse skips stretches without
any frame: --max-jump) is not waited out.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from kinfuse.errors import UsageError
from kinfuse.io.fused import FusedFrame

REBASE_USEC = 5_000_000
WAIT_STEP_S = 0.1


class Pacer:
    """wait(t_usec): sleep until t is due (module doc)."""

    def __init__(self, speed: float, stop: Callable[[], bool] | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep):
        if not 0 <= speed <= 1e6:  # NaN fails this too
            raise UsageError(f"--speed must be 0 (as fast as possible) or a positive factor, got "
                             f"{speed}")
        self.speed, self.stop, self.clock, self.sleep = speed, stop, clock, sleep
        self.origin: tuple[float, int] | None = None
        self.last_usec: int | None = None
        self.waited_s = 0.0

    def wait(self, t_usec: int) -> None:
        if self.speed == 0:
            return
        if self.origin is None or t_usec - self.last_usec > REBASE_USEC or t_usec < self.last_usec:
            self.origin = (self.clock(), t_usec)
        self.last_usec = t_usec
        due = self.origin[0] + (t_usec - self.origin[1]) / 1e6 / self.speed
        while True:
            left = due - self.clock()
            if left <= 0 or (self.stop is not None and self.stop()):
                return
            step = min(left, WAIT_STEP_S)
            self.sleep(step)
            self.waited_s += step


class Bridges:
    """The bridges asked for on the command line (module doc)."""

    def __init__(self, osc: str | None = None, osc_units: str = "mm", lsl: str | None = None,
                 lsl_slots: int = 4, rate_hz: float | None = None, up: np.ndarray | None = None,
                 speed: float | None = None, wall_clock: bool = False,
                 stop: Callable[[], bool] | None = None,
                 warn: Callable[[str], None] | None = None):
        from kinfuse.bridges import osc as osc_mod

        self.osc_target = None
        if osc is not None:
            host, port = osc_mod.parse_target(osc)
            osc_mod.resolve(host, port)
            self.osc_target = (host, port)
            if osc_units not in osc_mod.UNITS:
                raise UsageError(f"--osc-units must be mm or m, got {osc_units!r}")
        if lsl is not None:
            if not lsl.strip():
                raise UsageError("--lsl needs a stream name")
            from kinfuse.bridges.lsl import MAX_SLOTS, _pylsl

            if not 1 <= lsl_slots <= MAX_SLOTS:
                raise UsageError(f"--lsl-slots must be 1 to {MAX_SLOTS}, got {lsl_slots}")
            _pylsl()  # a missing pylsl or liblsl is said before fusing
        self.osc_units, self.lsl, self.lsl_slots = osc_units, lsl, lsl_slots
        self.rate_hz, self.up, self.wall_clock, self.warn = rate_hz, up, wall_clock, warn
        self.pacer = None if speed is None else Pacer(speed, stop)
        self.sinks: list = []
        self.first_sent: float | None = None  # time.monotonic() of the first frame sent

    def open(self, sensor_to_world=None, joint_set=None):
        """The sink factory: every bridge opened for this joint set; returns self."""
        from kinfuse.skeleton import K4ABT32

        js = joint_set or K4ABT32
        for s in self.sinks:  # a live rig's joint set changed: the bridges start again
            s.close()
        self.sinks = []
        if self.osc_target is not None:
            from kinfuse.bridges.osc import OscBridge

            self.sinks.append(OscBridge(*self.osc_target, js, self.osc_units, self.up,
                                        self.warn))
        if self.lsl is not None:
            from kinfuse.bridges.lsl import LslBridge

            self.sinks.append(LslBridge(self.lsl, js, self.lsl_slots, self.rate_hz or 30.0,
                                        self.wall_clock, self.warn))
        return self

    def send(self, frame: FusedFrame) -> None:
        if self.pacer is not None:
            self.pacer.wait(int(frame.timestamp_usec))
        if self.first_sent is None:
            self.first_sent = time.monotonic()
        for s in self.sinks:
            s.send(frame)

    def close(self) -> None:
        for s in self.sinks:
            s.close()

    @property
    def warnings(self) -> list[str]:
        return [w for s in self.sinks for w in s.warnings]

    def report(self) -> list[str]:
        lines = [s.report() for s in self.sinks]
        if self.pacer is not None and self.pacer.speed:
            lines.append(f"paced at {self.pacer.speed:g}x the recording's time")
        return lines
