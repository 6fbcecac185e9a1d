"""The instants a fuse of files goes through, read in this process or in a second one.

Reading (parsing, time alignment, the world transform, the body filter) and, for the tracked
matcher with a known up, the bodies' side evidence (TrackedMatcher.sides_ahead: what flip
repair needs of each body as reported, which depends on nothing the matching learns) can run
in a forked child (kinfuse.fuse.readahead) while this process matches and merges (and a third
writes, kinfuse.fuse.writebehind): on two cores the halves overlap (benchmarks/DECISIONS.md). The child runs the code the
sequential path runs, in the same order, so the output is the same byte for byte.
"""

from __future__ import annotations

import contextlib
import os
from typing import NamedTuple

import numpy as np

from kinfuse.fuse.readahead import ReadAhead
from kinfuse.fuse.world import Observations


def input_bytes(opened) -> int:
    """The streams' bytes on disk (0 for stdin)."""
    total = 0
    for s in opened:
        with contextlib.suppress(OSError, ValueError):
            total += os.path.getsize(s.info.path) if s.info.path != "-" else 0
    return total


def read_position(opened):
    """A callable giving (bytes read, bytes in all) of the streams' files, or None when no
    stream has a file of known size (stdin). The offset of a file is the kernel's, shared with
    a forked reading process (kinfuse.fuse.readahead): it counts what that process has read."""
    files = []
    for s in opened:
        f = getattr(s, "file", None)
        with contextlib.suppress(AttributeError, OSError, ValueError):
            if s.info.path != "-" and os.path.isfile(s.info.path):
                files.append((f.fileno(), os.path.getsize(s.info.path)))
    total = sum(size for _, size in files)
    if not total:
        return None

    def position() -> tuple[int, int]:
        done = 0
        for fd, size in files:
            with contextlib.suppress(OSError):
                done += min(os.lseek(fd, 0, os.SEEK_CUR), size)
        return done, total

    return position


# What the reading process's objects learn while reading, copied back when it ends (_finish
# reports them).
_TIMELINE_COUNTS = ("frames", "out_of_order", "duplicates", "interpolated", "jumped",
                    "first_usec", "last_usec")
_CLOCK_COUNTS = ("skipped_gaps", "reference_ended_usec")


class _FrameRef(NamedTuple):
    """What the fuse needs of a frame read in the other process: its id."""

    frame_id: int


@contextlib.contextmanager
def file_instants(timelines, clock, fusion, opened, parallel: bool, with_frames: bool, gather):
    """Within: an iterator of (t, observations, frames) of every instant of the clock
    (gather(t, timelines, poses, filt, J) makes one), read here or, parallel, in a second
    process whose counts are copied back at the end (as of the last batch received: after a
    stop, those of a few instants further)."""
    J = fusion.joint_set.n_joints

    def here():
        for t in clock:
            yield (t, *gather(t, timelines, fusion.poses, fusion.filt, J))

    if not parallel:
        yield here()
        return

    # the side evidence flip repair asks of every body, where it can be known ahead
    sides = (getattr(fusion.matcher, "sides_ahead", None) if fusion.flipper is not None
             else None)

    def packed():
        batch = []
        for t, obs, frames in here():
            refs = [(k, f.frame_id) for k, f in frames] if with_frames else []
            batch.append((t, obs, *((sides and sides(t, obs)) or (None, None)), refs))
            if len(batch) == BATCH:
                yield _stacked(batch)
                batch = []
        if batch:
            yield _stacked(batch)

    def counts():
        return ([{a: getattr(tl, a) for a in _TIMELINE_COUNTS} for tl in timelines],
                {a: getattr(clock, a) for a in _CLOCK_COUNTS},
                fusion.filt.dropped, [s.warnings for s in opened])

    with ReadAhead(packed, counts, batch=1) as child:
        yield (instant for stacked in child for instant in _unstacked(*stacked))
        # as of the last batch received: the end of the streams, or a little past a stop
        tls, clk, dropped, warnings = child.final
        for tl, c in zip(timelines, tls, strict=True):
            vars(tl).update(c)
        vars(clock).update(clk)
        fusion.filt.dropped = dropped
        for s, w in zip(opened, warnings, strict=True):
            s.warnings[:] = w


BATCH = 32  # instants per message: a few arrays to pickle per batch, not per instant
_FIELDS = ("sensor", "body_id", "positions_mm", "quat_wxyz", "confidence")


def _stacked(batch: list) -> tuple:
    """Instants (t, observations, face_cos, right, frame refs) as one array per field."""
    obs = [b[1] for b in batch]
    fields = [np.concatenate([getattr(o, f) for o in obs]) for f in _FIELDS]
    for k, dtype in ((2, float), (3, bool)):  # None where an instant has no bodies
        given = [b[k] for b in batch]
        fields.append(None if all(g is None for g in given) else np.concatenate(
            [np.zeros(0, dtype) if g is None else g for g in given]))
    return [b[0] for b in batch], [o.n for o in obs], fields, [b[4] for b in batch]


def _unstacked(ts: list, counts: list, fields: list, refs: list):
    """_stacked's instants back: (t, observations (views into the batch's arrays), frames)."""
    sensor, ids, pos, quat, conf, face_cos, right = fields
    start = 0
    for t, n, r in zip(ts, counts, refs, strict=True):
        s = slice(start, start + n)
        start += n
        obs = Observations(sensor[s], ids[s], pos[s], quat[s], conf[s], np.zeros(n, bool),
                           None if face_cos is None else face_cos[s],
                           None if right is None else right[s])
        yield t, obs, [(k, _FrameRef(i)) for k, i in r]
