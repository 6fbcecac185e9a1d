"""`kinfuse record --publish RIG`: every sensor's body frames on the network as they are tracked.

Beside the session's files, or instead of them (`--no-files`: `stream_rig`). A live device
delivers frames at its own pace; the simulator and MKV playback deliver them as fast as they
are computed, so for those the publisher waits for each frame's device time, as a rig would
deliver it: a fuser then sees real time whatever the source.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable

from kinfuse.errors import RecordError
from kinfuse.io.bodies_jsonl import header_record
from kinfuse.record.backend import Backend, SensorSpec, SessionSummary
from kinfuse.record.session import SensorStats, _check_sensors
from kinfuse.skeleton import BodyFrame
from kinfuse.transport import keys
from kinfuse.transport.publisher import SensorPublisher
from kinfuse.transport.session import open_session

LIVE_BACKENDS = ("k4a",)  # these deliver frames in real time by themselves


class RigPublisher:
    """Publishes body frames per sensor under kinfuse/<rig>/...: the Zenoh session opens at
    once (a bad endpoint fails before anything is recorded), `declare(sensors)` declares the
    sensors, then the object is called with (sensor id, BodyFrame). A context manager."""

    def __init__(self, rig: str, listen=(), connect=(), paced: bool = True):
        self.rig = keys.check_name(rig, "rig")
        self.paced = paced
        self._stack = contextlib.ExitStack()
        self.publishers: dict[str, SensorPublisher] = {}
        self._t0: tuple[float, int] | None = None  # (monotonic, device usec) of the first frame
        self.session = self._stack.enter_context(open_session(listen, connect))

    def declare(self, sensors: list[SensorSpec]) -> RigPublisher:
        for s in sensors:
            keys.check_name(s.id, "sensor")
        for s in sensors:
            if s.body_tracking:
                self.publishers[s.id] = self._stack.enter_context(SensorPublisher(
                    self.session, self.rig, header_record(s.id, s.joint_set, serial=s.serial,
                                                          depth_mode=s.depth_mode)))
        return self

    def __call__(self, sensor: str, frame: BodyFrame) -> None:
        pub = self.publishers.get(sensor)
        if pub is None:
            return
        if self.paced:
            if self._t0 is None:
                self._t0 = (time.monotonic(), int(frame.timestamp_usec))
            wait = self._t0[0] + (frame.timestamp_usec - self._t0[1]) / 1e6 - time.monotonic()
            if wait > 0:
                time.sleep(min(wait, 1.0))  # a frame far ahead (a clock jump) waits 1 s at most
        pub.publish(frame)

    def unheard_note(self) -> str | None:
        """A warning when frames were published and no subscriber ever took one."""
        published = sum(p.frames_published for p in self.publishers.values())
        if not published or any(p.frames_heard for p in self.publishers.values()):
            return None
        return (f"nobody subscribed to rig {self.rig!r} "
                f"({keys.rig_pattern(self.rig, 'bodies')}): the {published} frames published "
                "reached no one")

    def close(self) -> None:
        self._stack.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def stream_rig(backend: Backend, rig: str, seconds: float | None = None, listen=(), connect=(),
               stop: Callable[[], bool] | None = None,
               monitor: Callable[[dict[str, SensorStats]], None] | None = None,
               monitor_interval_s: float = 0.25) -> SessionSummary:
    """`record --publish RIG --no-files`: publish the backend's body frames, write nothing.
    Stops at the backend's end, after `seconds` of device time per sensor, or at stop()."""
    stop = stop or (lambda: False)
    limit = None if seconds is None else int(round(seconds * 1e6))
    stats: dict[str, SensorStats] = {}
    interrupted = False
    paced = backend.name not in LIVE_BACKENDS
    with RigPublisher(rig, listen, connect, paced) as publish, backend:
        sensors = list(backend.sensors)
        _check_sensors(sensors)
        if not any(s.body_tracking for s in sensors):
            raise RecordError("--publish --no-files: no sensor tracks bodies (the Body Tracking "
                              "SDK is missing?), so there is nothing to publish")
        stats = {s.id: SensorStats(s.id, s.serial, body_tracking=s.body_tracking)
                 for s in sensors}

        def done() -> bool:
            nonlocal interrupted
            if stop():
                interrupted = True
                return True
            started = [st for st in stats.values() if st.first_usec is not None]
            return limit is not None and bool(started) and all(
                st.last_usec is not None and st.last_usec - st.first_usec >= limit
                for st in started)

        publish.declare(sensors)
        last = 0.0
        for cap in backend.captures(done):
            st = stats.get(cap.sensor)
            if st is None:
                raise RecordError(f"the device backend delivered a capture of unknown "
                                  f"sensor {cap.sensor!r}")
            st.first_usec = cap.timestamp_usec if st.first_usec is None else st.first_usec
            st.dropped += cap.dropped
            if cap.bodies is not None and (limit is None or
                                           cap.bodies.timestamp_usec - st.first_usec < limit):
                publish(cap.sensor, cap.bodies)
                st.body_frames += 1
                st.bodies = cap.bodies.n_bodies
                st.body_ids.update(cap.bodies.ids.tolist())
                st._recent.append(time.monotonic())
            st.last_usec = max(st.last_usec or cap.timestamp_usec, cap.timestamp_usec)
            now = time.monotonic()
            if monitor is not None and now - last >= monitor_interval_s:
                last = now
                monitor(stats)
    notes = list(getattr(backend, "notes", []))
    if publish.unheard_note():
        notes.append(publish.unheard_note())
    return SessionSummary(session_dir=None, interrupted=interrupted,
                          sensors={sid: {**st.as_dict(), "mkv": None, "bodies": None,
                                         "wired_sync_mode": s.wired_sync_mode,
                                         "subordinate_delay_usec": s.subordinate_delay_usec}
                                   for s in sensors for sid, st in [(s.id, stats[s.id])]},
                          notes=notes)
