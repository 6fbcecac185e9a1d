"""Live offsets refined by the people's motion (kinfuse.fuse.offsets, the file mode's estimator).

The arrival-based offset (kinfuse.fuse.live_clock) maps a sensor's device time to the fuser's
clock as of when its frames are *published*: a sensor PC whose body tracking hands frames over
later than another's (a slower GPU, a queue in the tracker: real k4abt takes tens of ms per
frame and may lag by frames) looks as if its clock were that much later, and its people land on
later instants. The people's motion has no such bias: the same person moves the same way in
every sensor at the same moment. So each live sensor's recent frames (those with bodies, the
last WINDOW_USEC of them) are kept, and every EVERY_USEC a background thread runs the file
mode's lag search on them against the anchor sensor (the one whose instants the rig's grid
follows), on the fuser's clock as the arrival offsets map them. The search spans +-MAX_LAG_USEC
only: the arrival offset is right up to the PCs' pipeline latencies, well under that.

An estimate is applied once two in a row are confident (the cost's minimum CONFIDENT_CONTRAST_MM
clear of the typical lag's) and agree within a frame (one person seen by two sensors is often
all a rig has, so one track pair may suffice; two estimates 4 s apart guard against one
coincidence), and only where it moves the sensor by more than 1.5 frame periods from its current
mapping (APPLY_FRAMES): on a rig that delivers frames
promptly (and on a hardware-synchronised one, within a millisecond) the arrival offset is more
precise than a lag read from motion (a few ms to half a frame), so sub-frame estimates are
reported, not applied; an error of a frame or more is the pipeline bias this corrects.
The thread only reads copies and returns estimates; the fuser applies them between instants.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass

from kinfuse.fuse.offsets import (
    CONFIDENT_CONTRAST_MM,
    OffsetEstimate,
    TrackRecorder,
    estimate_offsets,
)

WINDOW_USEC = 30_000_000  # the frames of the last 30 s (several movements per pair, offsets.py)
EVERY_USEC = 4_000_000  # a new estimate at most this often (one costs ~0.1-0.3 s of CPU)
FIRST_USEC = 4_000_000  # the first once the rig has run this long (2 s pair overlap + margin)
MAX_LAG_USEC = 500_000
# An estimate moves a sensor only when it is more than 1.5 frame periods from the applied
# correction: trackers smooth each view differently, so the lag read from the skeletons' motion
# strays from the sensors' true offset by up to half a frame or more where the timestamps agree
# (measured: 22-24 ms for one sensor of bench_live's 4-sensor room, in each 20 s run)
APPLY_FRAMES = 1.5


class MotionRefiner:
    """Per sensor (by index) its recent frames with bodies, and estimates made off the fuser's
    thread. add() and clear() on the fuser's thread; due()/start() launch a job, poll() takes
    its result."""

    def __init__(self, joint_set, sensor_to_world: list, window_usec: int = WINDOW_USEC,
                 every_usec: int = EVERY_USEC, first_usec: int = FIRST_USEC,
                 max_lag_usec: int = MAX_LAG_USEC):
        self.joint_set = joint_set
        self.sensor_to_world = sensor_to_world
        self.window_usec = window_usec
        self.every_usec = every_usec
        self.max_lag_usec = max_lag_usec
        self.frames: dict[int, deque] = {}  # index -> (arrival usec, device usec, frame)
        self.next_usec: int | None = None
        self.first_usec = first_usec
        self.runs = 0
        self._job: threading.Thread | None = None
        self._result: dict | None = None

    def add(self, index: int, arrival_usec: int, device_usec: int, frame) -> None:
        q = self.frames.setdefault(index, deque())
        q.append((arrival_usec, device_usec, frame))
        while q and arrival_usec - q[0][0] > self.window_usec:
            q.popleft()

    def clear(self, index: int) -> None:
        """A sensor on a new clock (restart): its frames so far no longer map."""
        self.frames.pop(index, None)

    def due(self, now_usec: int) -> bool:
        if self.next_usec is None:
            self.next_usec = now_usec + self.first_usec
        return self._job is None and now_usec >= self.next_usec

    def start(self, now_usec: int, mapping: dict[int, tuple[str, float, float]],
              reference: int, period_usec: float) -> None:
        """Estimate every sensor in `mapping` (index -> (name, speed, arrival offset C: fuser
        time = device / speed + C)) against `reference`, in a thread."""
        self.next_usec = now_usec + self.every_usec
        if reference not in mapping or len(mapping) < 2:
            return
        snapshot = {i: list(self.frames.get(i, ())) for i in mapping}
        self._job = threading.Thread(target=self._run, daemon=True, name="kinfuse-motion",
                                     args=(snapshot, mapping, reference, period_usec))
        self._job.start()

    def _run(self, snapshot, mapping, reference, period_usec) -> None:
        try:
            recorders = {}
            for i, rows in snapshot.items():
                name, speed, offset = mapping[i]
                rec = recorders[name] = TrackRecorder(self.joint_set, self.sensor_to_world[i],
                                                      window_usec=10**15)
                for _, d, f in rows:
                    rec.add(int(round(d / (speed or 1.0) + offset)), f.ids, f.positions_mm,
                            f.confidence)
            estimates = estimate_offsets(recorders, {}, mapping[reference][0], period_usec,
                                         self.max_lag_usec)
            self._result = {i: estimates[mapping[i][0]] for i in mapping}
        except Exception as e:  # a bug here must not stop the fuser: reported, not raised
            self._result = {"error": f"{type(e).__name__}: {e}"}

    def poll(self) -> dict | None:
        """The finished job's estimates (index -> OffsetEstimate, or {"error": text}), once."""
        if self._job is None or self._job.is_alive():
            return None
        self._job = None
        self.runs += 1
        result, self._result = self._result, None
        return result


def confident(est: OffsetEstimate | None) -> bool:
    return (est is not None and est.error_usec is not None
            and est.contrast_mm >= CONFIDENT_CONTRAST_MM and est.pairs >= 1)


# The arrivals and the headers' device clocks agreeing this closely are two independent sources
# saying the same: a LAN delivers in well under a millisecond, and a pipeline lag that happened
# to equal the device clocks' offset to a millisecond would be a coincidence
AGREE_USEC = 1_000


@dataclass(frozen=True)
class Mapping:
    """How a sensor's device time goes to the fuser's clock: "arrivals" (the lower envelope,
    live_clock), "device" (the headers' device clocks: its time plus its header's
    time_offset_usec is the anchor's, as a file fuse takes it) or "motion" (the arrivals plus
    `correction_usec`, what the people's motion says)."""

    mode: str = "arrivals"
    correction_usec: float = 0.0


ARRIVALS = Mapping()


def decide(est: OffsetEstimate, previous: OffsetEstimate | None, current: Mapping,
           device_gap_usec: float | None, period_usec: float) -> Mapping:
    """The mapping after estimate `est` (the one before: `previous`). device_gap_usec: what
    the headers' device clocks add to the arrival mapping (None when unknown, e.g. the anchor
    itself restarted). The motion's error is a frame or so (see the module doc), so:
    - arrivals and device clocks agreeing within AGREE_USEC: the arrivals, whatever the motion;
    - motion that confirms the device clocks within a frame: the device clocks, exactly (an
      externally given value; one estimate suffices: noise landing within a frame of it by
      chance is unlikely, and the mapping it gives is the file fuse's);
    - arrivals and motion agreeing within a frame: the arrivals (the sensor keeps its instants);
    - two confident estimates in a row agreeing within a frame, more than APPLY_FRAMES from
      the arrivals and from the correction applied: that correction (a pipeline lag);
    - a correction that the latest estimate contradicts (more than a frame away) goes: a
      sensor is never kept against both its arrivals and its own latest estimate.
    An estimate that is not confident changes nothing."""
    if not confident(est):
        return current
    err = float(est.error_usec)
    if device_gap_usec is not None and abs(device_gap_usec) <= AGREE_USEC:
        return ARRIVALS
    if device_gap_usec is not None and abs(err - device_gap_usec) <= period_usec:
        return Mapping("device", device_gap_usec)
    if abs(err) <= period_usec:
        return ARRIVALS
    if (confident(previous) and abs(err - previous.error_usec) <= period_usec
            and abs(err) > APPLY_FRAMES * period_usec
            and (current.mode != "motion"
                 or abs(err - current.correction_usec) > APPLY_FRAMES * period_usec)):
        return Mapping("motion", err)
    if current.mode != "arrivals" and abs(current.correction_usec - err) > period_usec:
        return ARRIVALS
    return current
