"""A fused file (JSONL or MCAP) as per-person arrays on one time grid: what every export writes.

The grid: without a rate, one tick per fused frame at the file's own frame rate (the median
frame interval; fuse writes one frame per frame of its reference sensor, or at `fuse --rate`),
each frame on its nearest tick, its values as fused. With `rate_hz`, ticks every 1/rate from the
first fused frame and each person's positions interpolated linearly between the two fused
frames around a tick, when both hold that person and are at most MAX_BRIDGE_FRAMES fused frames
apart; otherwise the tick is a gap for them (the person was not seen, nothing is invented).
Confidence at an interpolated tick is the lower of the two frames'.

Everything is held in memory (float32 positions: about 0.4 kB per person and frame, so an hour
of 8 people at 30 Hz is ~350 MB): C3D and BVH need the whole take anyway (frame counts, median
bone lengths) before the first byte.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kinfuse.errors import UsageError
from kinfuse.skeleton import JointSet

MAX_BRIDGE_FRAMES = 2  # interpolate across one missing fused frame at most (--rate)


@dataclass
class Person:
    """One id's ticks on the grid (sorted, unique) and its values there."""

    id: int
    ticks: np.ndarray  # (n,) int64 indices into Grid.times_usec
    positions_mm: np.ndarray  # (n, J, 3) float64, world
    confidence: np.ndarray  # (n, J) uint8


@dataclass
class Grid:
    path: str
    joint_set: JointSet
    header: dict
    rate_hz: float
    times_usec: np.ndarray  # (K,) int64: the master-clock time of every tick
    people: dict[int, Person]

    @property
    def n_ticks(self) -> int:
        return len(self.times_usec)


def _read(path: str, persons: set[int] | None):
    """Every frame's timestamp, and per person its frame indices, positions and confidences."""
    from kinfuse.io.fused import FusedReader

    times: list[int] = []
    rows: dict[int, tuple[list, list, list]] = {}
    seen: set[int] = set()
    with FusedReader(path) as reader:
        for k, frame in enumerate(reader):
            times.append(int(frame.timestamp_usec))
            for i, pid in enumerate(frame.ids.tolist()):
                seen.add(pid)
                if persons is not None and pid not in persons:
                    continue
                r = rows.setdefault(pid, ([], [], []))
                r[0].append(k)
                r[1].append(frame.positions_mm[i].astype(np.float32))
                r[2].append(frame.confidence[i])
        info = reader.info
    return info, np.array(times, np.int64), rows, seen


def load(path, persons: list[int] | None = None, rate_hz: float | None = None) -> Grid:
    """The fused file at `path` on a grid (module doc); `persons` picks ids (all by default).
    UsageError for a file without people, an unknown id, a bad rate."""
    path = str(path)
    if rate_hz is not None and not 0 < rate_hz <= 10_000:  # NaN fails this too
        raise UsageError(f"--rate must be a positive number of Hz (at most 10000), got {rate_hz}")
    wanted = None if not persons else set(persons)
    info, times, rows, seen = _read(path, wanted)
    if not seen:
        raise UsageError(f"{path}: holds no people to export ({len(times)} frames, all empty)")
    if wanted is not None and wanted - seen:
        missing = ", ".join(str(p) for p in sorted(wanted - seen))
        raise UsageError(f"--person {missing}: not in {path} (it has "
                         f"{_id_list(sorted(seen))})")
    if np.any(np.diff(times) <= 0):
        raise UsageError(f"{path}: frame timestamps do not increase; not a fused file to export")
    steps = np.diff(times)
    own_rate = 1e6 / float(np.median(steps)) if len(steps) else 30.0
    if rate_hz is None:
        return _on_own_grid(path, info, times, rows, own_rate)
    return _resampled(path, info, times, rows, rate_hz, steps)


def _id_list(ids: list[int]) -> str:
    return ", ".join(map(str, ids[:20])) + (f", ... ({len(ids)} ids)" if len(ids) > 20 else "")


def _on_own_grid(path, info, times, rows, rate_hz) -> Grid:
    ticks_of_frame = np.rint((times - times[0]) * rate_hz / 1e6).astype(np.int64)
    # two frames on one tick (a jittery rate): the first keeps it
    n_ticks = int(ticks_of_frame[-1]) + 1
    grid_times = np.rint(times[0] + np.arange(n_ticks) * 1e6 / rate_hz).astype(np.int64)
    # a fused frame's tick keeps the frame's own time (the first, where two share one)
    grid_times[ticks_of_frame[::-1]] = times[::-1]
    people = {}
    for pid, (frames, pos, conf) in sorted(rows.items()):
        ticks = ticks_of_frame[np.array(frames)]
        keep = np.concatenate([[True], np.diff(ticks) > 0])
        people[pid] = Person(pid, ticks[keep], np.array(pos, np.float64)[keep],
                             np.array(conf, np.uint8)[keep])
    return Grid(path, info.joint_set, info.header, rate_hz, grid_times, people)


def _resampled(path, info, times, rows, rate_hz, steps) -> Grid:
    period = 1e6 / rate_hz
    n_ticks = int(np.floor((times[-1] - times[0]) / period + 1e-9)) + 1
    grid_times = np.rint(times[0] + np.arange(n_ticks) * period).astype(np.int64)
    max_span = MAX_BRIDGE_FRAMES * float(np.median(steps)) * 1.01 if len(steps) else 0.0
    people = {}
    for pid, (frames, pos, conf) in sorted(rows.items()):
        t = times[np.array(frames)]
        P = np.array(pos, np.float64)
        C = np.array(conf, np.uint8)
        hi = np.searchsorted(t, grid_times, side="left")  # first frame at or after the tick
        exact = (hi < len(t)) & (t[np.minimum(hi, len(t) - 1)] == grid_times)
        lo = hi - 1
        inside = (lo >= 0) & (hi < len(t))
        lo_c, hi_c = np.clip(lo, 0, len(t) - 1), np.clip(hi, 0, len(t) - 1)
        span = t[hi_c] - t[lo_c]
        bridge = inside & ~exact & (span <= max_span)
        ticks = np.nonzero(exact | bridge)[0]
        if not len(ticks):
            continue  # seen only between ticks: nothing at this rate
        w = np.zeros(n_ticks)
        w[bridge] = (grid_times[bridge] - t[lo_c[bridge]]) / span[bridge]
        a = np.where(exact, hi_c, lo_c)[ticks]
        b = np.where(exact, hi_c, hi_c)[ticks]
        wt = w[ticks][:, None, None]
        positions = P[a] * (1 - wt) + P[b] * wt
        confidence = np.minimum(C[a], C[b])
        people[pid] = Person(pid, ticks.astype(np.int64), positions, confidence)
    if not people:
        raise UsageError(f"{path}: at --rate {rate_hz:g} Hz no tick falls where a person is seen")
    return Grid(path, info.joint_set, info.header, rate_hz, grid_times, people)
