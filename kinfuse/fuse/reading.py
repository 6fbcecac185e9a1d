"""The instants a fuse of files goes through, read in this process or in a second one.

Reading (parsing, time alignment, the world transform, the body filter) and, for the tracked
matcher with a known up, the bodies' side evidence (TrackedMatcher.sides_ahead: what flip
repair needs of each body as reported, which depends on nothing the matching learns) can run
in a forked child (kinfuse.fuse.readahead) while this process matches, merges and writes: on
two cores a fuse's two halves overlap (benchmarks/RESULTS.md). The child runs the code the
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
        for t, obs, frames in here():
            refs = [(k, f.frame_id) for k, f in frames] if with_frames else []
            face_cos, right = (sides and sides(t, obs)) or (None, None)
            yield (t, obs.sensor, obs.body_id, obs.positions_mm, obs.quat_wxyz, obs.confidence,
                   face_cos, right, refs)

    def counts():
        return ([{a: getattr(tl, a) for a in _TIMELINE_COUNTS} for tl in timelines],
                {a: getattr(clock, a) for a in _CLOCK_COUNTS},
                fusion.filt.dropped, [s.warnings for s in opened])

    with ReadAhead(packed, counts) as child:
        yield ((t, Observations(sensor, ids, pos, quat, conf, np.zeros(len(sensor), bool),
                                face_cos, right), [(k, _FrameRef(i)) for k, i in refs])
               for t, sensor, ids, pos, quat, conf, face_cos, right, refs in child)
        # as of the last batch received: the end of the streams, or a little past a stop
        tls, clk, dropped, warnings = child.final
        for tl, c in zip(timelines, tls, strict=True):
            vars(tl).update(c)
        vars(clock).update(clk)
        fusion.filt.dropped = dropped
        for s, w in zip(opened, warnings, strict=True):
            s.warnings[:] = w
