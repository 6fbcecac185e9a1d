"""Time alignment: each sensor's bodies at the output instants, on the master clock.

A SensorTimeline reads one body stream lazily, keeping only the frames just before and just
after the instant asked for, so memory does not grow with the length of the input. Master time
is device time plus the sensor's offset; streams without timestamps (NTU) count frames at their
rate. Frames whose time does not increase are dropped and counted.
"""

from __future__ import annotations

import numpy as np

from kinfuse.geometry import quat_slerp
from kinfuse.io.base import BodyStream
from kinfuse.skeleton import BodyFrame

# A real body stream pauses for seconds (a USB hiccup, a restarted tracker), not for minutes: a
# frame this far past the one before is a jump of the clock or a corrupt timestamp.
MAX_JUMP_USEC = 60_000_000


class SensorTimeline:
    """One sensor's frames on the master clock, sampled at increasing instants by `at(t)`."""

    def __init__(self, stream: BodyStream, offset_usec: int = 0, max_gap_usec: int = 50_000,
                 snap_usec: int = 1_000, max_jump_usec: int = MAX_JUMP_USEC):
        self.stream = stream
        self.sensor = stream.info.sensor
        self.offset_usec = int(offset_usec)
        self.max_gap_usec = int(max_gap_usec)
        self.hold_usec = self.max_gap_usec // 2  # a body seen in one frame only counts this near
        self.snap_usec = int(snap_usec)  # closer than this, take the frame as is (sub-mm motion)
        self.has_timestamps = stream.info.has_timestamps
        self.period_usec = 1e6 / stream.info.rate_hz
        self._frames = iter(stream)
        self._index = 0
        self.first_usec: int | None = None
        self.last_usec: int | None = None
        self.frames = 0
        self.out_of_order = 0
        self.duplicates = 0
        self.interpolated = 0
        self.max_jump_usec = int(max_jump_usec)
        self.jumped = 0  # frames dropped for lying more than max_jump_usec past the one before
        self.prev: BodyFrame | None = None
        self.next: BodyFrame | None = self._read()

    def _read(self) -> BodyFrame | None:
        for frame in self._frames:
            if self.has_timestamps:
                t = int(frame.timestamp_usec) + self.offset_usec
            else:
                t = int(round(self._index * self.period_usec)) + self.offset_usec
            self._index += 1
            if self.last_usec is not None and t - self.last_usec > self.max_jump_usec:
                self.jumped += 1  # a clock jump or a corrupt timestamp: following it would
                continue  # stretch the output over the gap, one empty frame per period
            if self.last_usec is not None and t <= self.last_usec:
                if t == self.last_usec:
                    self.duplicates += 1
                else:
                    self.out_of_order += 1
                continue
            if self.first_usec is None:
                self.first_usec = t
            self.last_usec = t
            self.frames += 1
            frame.timestamp_usec = t
            return frame
        return None

    @property
    def exhausted(self) -> bool:
        return self.next is None

    def skip_before(self, t: int) -> None:
        while self.next is not None and self.next.timestamp_usec < t:
            self.prev = self.next
            self.next = self._read()

    def at(self, t: int) -> BodyFrame | None:
        """This sensor's bodies at master time t (instants must not decrease), or None when it
        has no frame near enough."""
        while self.next is not None and self.next.timestamp_usec <= t:
            self.prev = self.next
            self.next = self._read()
        a, b = self.prev, self.next
        da = t - a.timestamp_usec if a is not None else None
        db = b.timestamp_usec - t if b is not None else None
        if da is not None and da <= self.snap_usec:
            return a
        if db is not None and db <= self.snap_usec:
            return b
        if da is not None and db is not None and da + db <= self.max_gap_usec:
            self.interpolated += 1
            return interpolate(a, b, t, self.hold_usec)
        near, d = (a, da) if db is None or (da is not None and da <= db) else (b, db)
        if near is not None and d <= self.hold_usec:
            return near
        return None


def interpolate(a: BodyFrame, b: BodyFrame, t: int, hold_usec: int) -> BodyFrame:
    """Bodies at time t between frames a and b, per body id: linear positions, slerped
    orientations; a body in only one of the two is kept if that frame is within hold_usec."""
    alpha = (t - a.timestamp_usec) / (b.timestamp_usec - a.timestamp_usec)
    same = _same_sorted_ids(a.ids, b.ids)
    if same:  # the usual case, the same bodies in both frames: what intersect1d would give
        common = a.ids
        ia = ib = np.arange(len(common))
    else:
        common, ia, ib = np.intersect1d(a.ids, b.ids, assume_unique=True, return_indices=True)
    pos = a.positions_mm[ia] + alpha * (b.positions_mm[ib] - a.positions_mm[ia])
    quat = quat_slerp(a.quat_wxyz[ia], b.quat_wxyz[ib], alpha)
    near, i_near = (a, ia) if alpha <= 0.5 else (b, ib)
    conf = near.confidence[i_near]
    if not same and (1 - alpha if alpha > 0.5 else alpha) * (
            b.timestamp_usec - a.timestamp_usec) <= hold_usec:
        # ids of near not in common (a few ids: a comparison table beats np.isin's set-up)
        only = ~(near.ids[:, None] == common[None, :]).any(1)
        if only.any():
            common = np.concatenate([common, near.ids[only]])
            pos = np.concatenate([pos, near.positions_mm[only]])
            quat = np.concatenate([quat, near.quat_wxyz[only]])
            conf = np.concatenate([conf, near.confidence[only]])
    return BodyFrame(int(t), near.frame_id, common, pos, quat, conf)


def _same_sorted_ids(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two frames hold the same body ids in the same ascending order."""
    n = len(a)
    return n == len(b) and n > 0 and bool(np.array_equal(a, b)) and (
        n == 1 or bool(np.all(a[1:] > a[:-1])))


class Clock:
    """Output instants: the reference sensor's frames, or a fixed rate. When the reference
    stream ends before the others, the clock goes on at its mean frame period."""

    def __init__(self, timelines: list[SensorTimeline], reference: int = 0,
                 rate_hz: float | None = None):
        self.timelines = timelines
        self.reference = timelines[reference]
        self.rate_hz = rate_hz
        self.reference_ended_usec: int | None = None
        self.skipped_gaps = 0  # stretches of more than max_jump_usec without any frame
        self.max_jump_usec = min(tl.max_jump_usec for tl in timelines)

    def _past_gap(self, t: int, k: int, t0: int, step: float) -> int | None:
        """The step index to go on from when no stream has a frame within max_jump_usec of t
        (the output skips the gap instead of filling it with empty frames), else None."""
        nexts = [tl.next.timestamp_usec for tl in self.timelines if tl.next is not None]
        recent = any(tl.prev is not None and t - tl.prev.timestamp_usec <= tl.hold_usec
                     for tl in self.timelines)
        if recent or not nexts or min(nexts) - t <= self.max_jump_usec:
            return None
        self.skipped_gaps += 1
        return max(k + 1, int((min(nexts) - t0) // step))

    def _others_pending(self, t: int) -> bool:
        return any(
            tl.next is not None or (tl.last_usec is not None and tl.last_usec + tl.hold_usec >= t)
            for tl in self.timelines
        )

    def __iter__(self):
        if self.rate_hz:
            starts = [tl.next.timestamp_usec for tl in self.timelines if tl.next is not None]
            if not starts:
                return
            step = 1e6 / self.rate_hz
            t0, k = min(starts), 0
            while True:
                t = t0 + int(round(k * step))
                for tl in self.timelines:  # frames too old for t will never be used
                    tl.skip_before(t - tl.hold_usec)
                if not self._others_pending(t):
                    return
                skip = self._past_gap(t, k, t0, step)
                if skip is not None:
                    k = skip
                    continue
                yield t
                k += 1
        ref = self.reference
        t = None
        while ref.next is not None:
            t = ref.next.timestamp_usec
            yield t
        if t is None or ref.frames < 2:
            return
        step = (ref.last_usec - ref.first_usec) / (ref.frames - 1)
        k = 1
        while True:
            tk = t + int(round(k * step))
            for tl in self.timelines:  # frames too old for tk will never be used
                tl.skip_before(tk - tl.hold_usec)
            if all(tl.next is None for tl in self.timelines):
                return
            self.reference_ended_usec = t
            skip = self._past_gap(tk, k, t, step)
            if skip is not None:
                k = skip
                continue
            yield tk
            k += 1
