"""`kinfuse publish`: recorded body streams replayed as a live rig, paced by their timestamps.

Every stream (any readable format) becomes one sensor of the rig; frames go out in the order of
their time on the recording's master clock (device time plus the stream's time offset: the
header's, or `time_offsets`), at `speed` times real time (0: as fast as possible), as the
sensors of a live rig would deliver them; the timestamps published stay device time. Empty
frames go out too (a fuser then knows the sensor saw nobody rather than waiting for it). A
time offset other than the recording's makes a stream come that much early or late against
the others: a sensor PC whose body tracking lags (what the fuser's offsets from the people's
motion correct, kinfuse.fuse.live_motion). With `loop` the
streams start again after the last frame, their timestamps shifted on by the span played plus
one frame period, as a device whose clock runs on would report them.
"""

from __future__ import annotations

import contextlib
import heapq
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from kinfuse.errors import UsageError
from kinfuse.io import detect_kind, open_stream, stream_sensors
from kinfuse.io.bodies_jsonl import header_record
from kinfuse.transport import keys
from kinfuse.transport.publisher import SensorPublisher
from kinfuse.transport.session import open_session

_MAX_SLEEP_S = 0.1  # sleep in slices, so that a stop request is seen at once at any --speed
# --speed 0 sends the whole recording in a moment: it first waits this long at most for a
# subscriber of every sensor (a fuser's subscriptions reach a publisher some ms after it
# connects; frames put before that go nowhere), so that a fuser started first gets every frame
SUBSCRIBER_WAIT_S = 10.0


@dataclass
class PublishSummary:
    rig: str
    sensors: dict[str, dict] = field(default_factory=dict)  # frames, first/last device usec
    passes: int = 0
    first_device_usec: int | None = None
    wall_s: float = 0.0
    interrupted: bool = False
    warnings: list[str] = field(default_factory=list)


def _entries(paths) -> list[tuple[str, str | None]]:
    """(path, sensor) per sensor: a capture MCAP gives every sensor it holds."""
    out = []
    for p in map(str, paths):
        if p != "-" and detect_kind(p) == "mcap":
            out.extend((p, s) for s in stream_sensors(p))
        else:
            out.append((p, None))
    return out


def _header(stream, speed: float) -> dict:
    """The stream's header (a body-stream JSONL's own, else one built from what the reader
    knows), plus the replay's speed: device time runs `speed` times faster than the fuser's."""
    info = stream.info
    if isinstance(getattr(stream, "header", None), dict):
        header = {**stream.header, "sensor": info.sensor}
    else:
        header = header_record(info.sensor, info.joint_set, info.frame,
                               info.time_offset_usec or None)
    return {**header, "speed": speed}


def _frames(stream, shift_usec: int):
    """(device usec, frame) of a stream, timestamps shifted (frame-index time for NTU)."""
    period = 1e6 / stream.info.rate_hz
    for i, frame in enumerate(stream):
        if not stream.info.has_timestamps:
            frame.timestamp_usec = int(round(i * period))
        frame.timestamp_usec = int(frame.timestamp_usec) + shift_usec
        yield frame.timestamp_usec, frame


def _tagged(stream, k: int, shift_usec: int, offset_usec: int):
    for t, frame in _frames(stream, shift_usec):
        yield t + offset_usec, k, frame


def publish_streams(paths, rig: str, speed: float = 1.0, loop: bool = False, listen=(),
                    connect=(), stop: Callable[[], bool] | None = None,
                    progress: Callable | None = None, on_ready: Callable | None = None,
                    time_offsets: dict[str, int] | None = None) -> PublishSummary:
    """Publish body streams as rig `rig` until they end (or forever with `loop`, until
    `stop()`). time_offsets: per sensor, usec on its device time that puts it on the master
    clock the streams are paced by (default the header's). Returns a PublishSummary; bad
    names, streams or endpoints raise UsageError / FormatError before anything is published."""
    keys.check_name(rig, "rig")
    if not 0 <= speed <= 1e6:  # NaN fails this too
        raise UsageError(f"--speed must be a number from 0 (as fast as possible) to 1e6, got {speed}")
    if not paths:
        raise UsageError("no body streams given")
    entries = _entries(paths)
    summary = PublishSummary(rig)
    with contextlib.ExitStack() as stack:
        streams = [stack.enter_context(open_stream(p, sensor=s)) for p, s in entries]
        names = [s.info.sensor for s in streams]
        for s in streams:
            keys.check_name(s.info.sensor, "sensor")
            if names.count(s.info.sensor) > 1:
                raise UsageError(f"{s.info.path}: sensor {s.info.sensor!r} is given twice")
        offsets = dict(time_offsets or {})
        unknown = sorted(set(offsets) - set(names))
        if unknown:
            raise UsageError(f"--time-offset names unknown sensor(s) {', '.join(unknown)} "
                             f"(streams have {', '.join(names)})")
        offsets = [int(offsets.get(s.info.sensor, s.info.time_offset_usec or 0)) for s in streams]
        session = stack.enter_context(open_session(listen, connect))
        pubs = [stack.enter_context(SensorPublisher(session, rig, _header(s, speed))) for s in streams]
        for name in names:
            summary.sensors[name] = {"frames": 0, "first_usec": None, "last_usec": None,
                                     "heard": 0}
        if on_ready is not None:
            on_ready(pubs)
        if speed == 0 and _wait_for_subscribers(pubs, stop):
            for p in pubs:
                p.announce()
        t_start = time.monotonic()
        shift = 0
        while True:
            summary.passes += 1
            if summary.passes > 1:
                streams = [stack.enter_context(open_stream(p, sensor=s)) for p, s in entries]
            span = _play(streams, pubs, names, shift, speed, summary, stop, progress, t_start,
                         offsets)
            if summary.interrupted or not loop or span is None:
                break
            shift = span  # the next pass starts one period after this one's last frame
        summary.wall_s = time.monotonic() - t_start
        for name, p in zip(names, pubs, strict=True):
            summary.sensors[name]["heard"] = p.frames_heard
        if not any(p.frames_heard for p in pubs) and any(p.frames_published for p in pubs):
            how = (f"a fuser must --connect to {', '.join(listen)}" if listen else
                   f"is a fuser or router listening at {', '.join(connect)}?" if connect else
                   "without endpoints, a fuser on this LAN finds it by multicast: is one running?")
            summary.warnings.append(
                f"nobody subscribed to rig {rig!r} ({keys.rig_pattern(rig, 'bodies')}): the "
                f"{sum(p.frames_published for p in pubs)} frames published reached no one ({how})")
    return summary


def _wait_for_subscribers(pubs, stop) -> bool:
    """Wait (SUBSCRIBER_WAIT_S at most) until every sensor has a subscriber; whether any has."""
    end = time.monotonic() + SUBSCRIBER_WAIT_S
    while not all(p.heard() for p in pubs):
        if time.monotonic() > end or (stop is not None and stop()):
            break
        time.sleep(0.01)
    return any(p.heard() for p in pubs)


def _play(streams, pubs, names, shift, speed, summary, stop, progress, t_start, offsets):
    """One pass over the streams (t: master time, device time plus the stream's offset);
    returns the shift for the next pass (None: nothing played)."""
    merged = heapq.merge(*[_tagged(s, k, shift, offsets[k]) for k, s in enumerate(streams)],
                         key=lambda x: (x[0], x[1]))
    first = last = None
    count = 0
    for t, k, frame in merged:
        if summary.passes == 1 and first is None:
            summary.first_device_usec = t
        first = t if first is None else first
        if speed > 0:
            due = t_start + (t - summary.first_device_usec) / 1e6 / speed
            while True:
                wait = due - time.monotonic()
                if wait <= 0 or (stop is not None and stop()):
                    break
                time.sleep(min(wait, _MAX_SLEEP_S))
        if stop is not None and stop():
            summary.interrupted = True
            return None
        pubs[k].publish(frame)
        info = summary.sensors[names[k]]
        info["frames"] += 1
        d = int(frame.timestamp_usec)
        info["first_usec"] = d if info["first_usec"] is None else info["first_usec"]
        info["last_usec"] = d
        last = t
        count += 1
        if progress is not None and count % 30 == 0:
            progress(count, None, f"pass {summary.passes}")
    if last is None:
        return None
    period = (last - first) / max(count / max(len(streams), 1) - 1, 1)
    return last + int(round(period)) - summary.first_device_usec
