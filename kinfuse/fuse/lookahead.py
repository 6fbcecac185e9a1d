"""Bounded look-ahead for file input: output frames wait a few seconds, so that a person's
left/right labelling decided later from better evidence also holds for the frames before it.

Why: a newcomer's labelling is often a guess when they appear. Two sensors on opposite sides
report two mirror images of them (the one seeing the back took it for a front, DESIGN.md: real
k4abt reports a body seen from behind facing the camera, left and right swapped, for the life of
its track), so nothing in those first frames says which is right. The evidence comes later: a
sensor that sees the person's back and reports it as a back (kinfuse.fuse.segments), a face
pointing against the labelled torso, walking (kinfuse.fuse.match_tracked). When it turns a track
whose labelling was a guess since some time (the track's birth, its revival after being hidden,
or the last evidence that confirmed or turned it), every frame of that stretch was mirrored the
same way: the tracked matcher reports the stretch (`Revision`) and this buffer relabels the
person's frames it still holds. Frames older than the horizon are written as they are.

Only file input waits: live fusion (fuse/live.py) and --follow write every frame at once.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from kinfuse.io.fused import FusedFrame


@dataclass(frozen=True)
class Revision:
    """The output id `person`'s labelling was mirrored from first_usec to last_usec
    (inclusive)."""

    person: int
    first_usec: int
    last_usec: int


class RevisionBuffer:
    """Holds (frame, inputs) pairs for `horizon_usec` and relabels held frames on revisions.
    mirror: the joint set's left/right permutation."""

    def __init__(self, horizon_usec: int, mirror: np.ndarray):
        self.horizon_usec = int(horizon_usec)
        self.mirror = np.asarray(mirror)
        self._held: deque = deque()
        self.revised_person_frames = 0  # output person-frames relabelled after the fact
        self.relabelled_delta = 0  # change in output person-frames flagged relabelled

    def push(self, frame: FusedFrame, inputs) -> list:
        """Hold a new frame; return the (frame, inputs) pairs now older than the horizon."""
        self._held.append((frame, inputs))
        out = []
        t = frame.timestamp_usec
        while self._held and t - self._held[0][0].timestamp_usec > self.horizon_usec:
            out.append(self._held.popleft())
        return out

    def drain(self) -> list:
        """Every frame still held, oldest first."""
        out = list(self._held)
        self._held.clear()
        return out

    def revise(self, revisions) -> None:
        """Relabel the held frames each revision covers."""
        for r in revisions:
            for frame, _ in self._held:
                t = frame.timestamp_usec
                if t < r.first_usec or t > r.last_usec:
                    continue
                rows = np.nonzero(frame.ids == r.person)[0]
                for b in rows.tolist():
                    self._relabel(frame, b)

    def _relabel(self, frame: FusedFrame, b: int) -> None:
        m = self.mirror
        frame.positions_mm[b] = frame.positions_mm[b][m]
        frame.quat_wxyz[b] = frame.quat_wxyz[b][m]
        frame.confidence[b] = frame.confidence[b][m]
        src = frame.sources[b] = [(s, body, not r) for s, body, r in frame.sources[b]]
        now = any(r for _, _, r in src)
        self.relabelled_delta += int(now) - int(bool(frame.relabelled[b]))
        frame.relabelled[b] = now
        self.revised_person_frames += 1
