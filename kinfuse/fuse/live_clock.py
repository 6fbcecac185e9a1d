"""Live time: each sensor's device clock mapped onto the fuser's, snapped to the rig's instants.

Device clocks of different machines share no epoch, so a sensor's device time d maps to the
fuser's clock (wall-clock microseconds) as R = d / speed + C, where C is estimated from arrival
times: the lower envelope of (arrival - d / speed) over a sliding window. A message is never
delivered before it was sent and only ever later (queues, scheduling, a busy network), so the
smallest recent differences are the offset plus the link's minimal delay; the window is short
enough (OFFSET_WINDOW_USEC) to follow device clocks drifting apart by tens of ppm. `speed` is the
header's (a replay by `kinfuse publish --speed X`; a live device is 1); speed 0 (a replay as fast
as possible) has no timing to learn from: the header's time_offset_usec keeps the streams on
one clock (a recording's), anchored once at the first arrival.

The rig's instants are a grid of the first live sensor's frame period from its first mapped
frame, moving with that sensor's offset estimate while it lives on the same clock (so its frames
keep their instants and the others snap by their offset relative to it: delays that the two
share cancel); a sensor's frame goes to the nearest instant. No hysteresis: the offset only improves
(a new minimum), and a sensor whose estimate was too late at its start must move back to the
right instant at once; a sensor whose frames sit halfway between two instants (an
unsynchronised rig) crosses over at most when its estimate moves, costing one frame.
"""

from __future__ import annotations

import numpy as np

OFFSET_WINDOW_USEC = 10_000_000  # lower envelope over the last 10 s of arrivals
BUCKET_USEC = 1_000_000  # one minimum per second of arrivals
WARMUP_FRAMES = 8  # frames a (re)started sensor only teaches its offset (~0.27 s at 30 Hz)
# A mapped time this far from the running offset is a new device clock (a restarted publisher,
# a device reset, a looping replay): re-learn the offset rather than drop every frame as late.
CLOCK_JUMP_USEC = 500_000


class OffsetEstimator:
    """C of one sensor's clock: the lower envelope of (arrival - device / speed)."""

    def __init__(self, speed: float = 1.0, fixed_usec: int | None = None):
        self.speed = float(speed)
        self.fixed_usec = fixed_usec  # speed 0: no learning, C given
        self.samples = 0
        self._buckets: list[tuple[int, float]] = []  # (bucket index, minimum) oldest first
        self.value: float | None = None if fixed_usec is None else float(fixed_usec)

    def device_to_rig(self, device_usec: int) -> float:
        return device_usec / (self.speed or 1.0) + self.value

    def raw(self, device_usec: int, arrival_usec: int) -> float:
        return arrival_usec - device_usec / (self.speed or 1.0)

    def add(self, device_usec: int, arrival_usec: int) -> None:
        self.samples += 1
        if self.fixed_usec is not None:
            return
        x = self.raw(device_usec, arrival_usec)
        b = arrival_usec // BUCKET_USEC
        if self._buckets and self._buckets[-1][0] == b:
            if x < self._buckets[-1][1]:
                self._buckets[-1] = (b, x)
        else:
            self._buckets.append((b, x))
        keep = b - OFFSET_WINDOW_USEC // BUCKET_USEC
        while self._buckets[0][0] <= keep:
            self._buckets.pop(0)
        self.value = min(m for _, m in self._buckets)

    def jumped(self, device_usec: int, arrival_usec: int) -> bool:
        """Whether this frame says the device clock is not the one learnt (restart, reset)."""
        return (self.fixed_usec is None and self.value is not None
                and abs(self.raw(device_usec, arrival_usec) - self.value) > CLOCK_JUMP_USEC)


class InstantGrid:
    """The rig's instants: R0 + k * period on the fuser's clock (usec). Their timestamps
    (`time`) start at R0 and step by the frame period in device time (`step_usec`: the period
    times the replay's speed), so that the fusion sees the motion at its real pace whatever
    the speed of a replay."""

    def __init__(self, origin_usec: float, period_usec: float, step_usec: float | None = None):
        self.origin_usec = float(origin_usec)
        self.period_usec = float(period_usec)
        self.step_usec = float(step_usec if step_usec is not None else period_usec)
        # where instant 0 lies now on the fuser's clock: it moves with the anchor sensor's offset
        # estimate (follow), so that the anchor's frames stay on their instants however that
        # estimate improves and the others snap relative to it; the timestamps keep origin_usec
        self.snap_origin_usec = self.origin_usec
        self._anchor_base: float | None = None

    def time(self, k: int) -> int:
        return int(round(self.origin_usec + k * self.step_usec))

    def snap_usec(self, k: int) -> float:
        """Where instant k lies now on the fuser's clock."""
        return self.snap_origin_usec + k * self.period_usec

    def nearest(self, rig_usec: float) -> int:
        return int(np.floor((rig_usec - self.snap_origin_usec) / self.period_usec + 0.5))

    def follow(self, offset_usec: float) -> None:
        """The anchor sensor's current offset estimate (its first call fixes the base)."""
        if self._anchor_base is None:
            self._anchor_base = offset_usec
        self.snap_origin_usec = self.origin_usec + offset_usec - self._anchor_base


def frame_period_usec(device_usec: list[int], speed: float) -> float | None:
    """A stream's frame period in fuser time from its first frames' device times (their median
    spacing: a dropped frame doubles one gap, not the median)."""
    d = np.diff(np.asarray(device_usec, np.float64))
    d = d[d > 0]
    if not len(d):
        return None
    return float(np.median(d)) / (speed or 1.0)
