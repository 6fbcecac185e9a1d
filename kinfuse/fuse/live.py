"""fuse_live: a rig's sensors heard over Zenoh, fused as their frames arrive.

The fusion is the file pipeline's (kinfuse.fuse.pipeline: build_fusion, observe, fuse_observed);
only the source differs: frames come from kinfuse/<rig>/*/bodies, each sensor's clock mapped to
the fuser's (kinfuse.fuse.live_clock). Bounded latency: an instant is fused once every sensor
being waited for has reported it (or a later one), or max_wait after its first frame arrived;
a frame for an instant already written is late: counted and dropped, the output never goes
back. A sensor is waited for while its publisher's liveliness token lives and its last frame
is no older than STALE_USEC; a returning publisher (a new token, or a jump of its clock) learns
its offset again for WARMUP_FRAMES frames and is back, those frames then placed on the instants
not yet written. The first instant waits (START_HOLD_USEC at most) for every sensor heard from
to be through its warm-up, so that people are first tracked from all their views, as in a file
fuse of the same streams. The matcher keeps its tracks meanwhile, so people seen by the other
sensors keep their ids across a sensor's gap. Which frames the output holds is in the summary
(fused_spans_device_usec per sensor): a file fuse of exactly those frames gives the same output.

Bad messages never stop the fuser: each is counted per sensor (malformed, no header, joint set,
not in the extrinsics, another publisher of the sensor, time going backwards) and summarised.
"""

from __future__ import annotations

import logging
import queue
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from kinfuse.errors import FormatError, UsageError
from kinfuse.fuse.live_clock import (
    WARMUP_FRAMES,
    InstantGrid,
    OffsetEstimator,
    frame_period_usec,
)
from kinfuse.fuse.live_motion import ARRIVALS, Mapping, MotionRefiner, confident, decide
from kinfuse.fuse.pipeline import (
    FuseSummary,
    build_fusion,
    check_options,
    fuse_observed,
    observe,
    open_writer,
)
from kinfuse.io.extrinsics import Extrinsics, read_extrinsics
from kinfuse.io.fused import frame_line
from kinfuse.io.fused import header_record as fused_header_record
from kinfuse.io.output import check_target
from kinfuse.skeleton import K4ABT32
from kinfuse.transport import keys, wire

_log = logging.getLogger(__name__)  # -v: sensors joining, leaving, (re)learning clocks

# A device clock steps by a frame period, a few after dropped frames; a step up to this is the
# same clock even when the frame came late
MAX_DEVICE_STEP_USEC = 1_000_000
STALE_USEC = 200_000  # a live sensor silent this long is not waited for (6 frames at 30 Hz)
# At the start the first instant waits for every sensor heard from to finish its warm-up (they
# start within a frame or two of each other when a rig starts together), so that the tracks are
# born from every view as a file fuse of the same streams would; a sensor that announced itself
# but sends nothing holds the start this long at most
START_HOLD_USEC = 1_000_000
# Frames that come before their publisher's header (Zenoh delivers the header's put and the
# frames through different subscribers, in no fixed order; a replay as fast as possible sends
# its first frames right after the header, hundreds before the fuser's header callback runs
# on a loaded machine) wait for it, this many per sensor (10 s at 30 Hz, a few MB)
EARLY_FRAMES = 300
MAX_SPANS = 1000  # fused spans listed per sensor in --stats (a long run with gaps keeps the first)
# Every sensor's frames of the last HISTORY_USEC (device time) are kept: when a sensor's
# mapping changes (the people's motion, live_motion.decide), the fusion is rebuilt from them on
# the new instants, so that the tracks (ids, smoothing) from then on are those of a file fuse of
# the same streams, not of the frames placed wrongly so far (30 s at 30 Hz: a few MB)
HISTORY_USEC = 30_000_000
# A sensor that missed this many instants in a row has stalled (a tracker dropping one frame
# misses one; two in a row is a stall, or a PC gone): not waited for until its next frame, so
# the others do not wait --max-wait-ms on every instant until STALE_USEC says it is gone
MISSED_IN_A_ROW = 2
# An instant that every waited sensor has reported is still held for a live sensor that is not
# waited for (stalled, or just back) until its usual lag after the instant plus this: on a
# synchronised rig its frames come within a millisecond of the others', and the first frame
# after a stall would otherwise come late, the instant already written. 10 ms: a publisher on
# a busy PC is scheduled in slices of a few ms, so two frames taken together may leave that
# far apart (seen at load 12 on 2 cores with 3 ms: the first frame after a stall came late)
HOLD_MARGIN_USEC = 10_000
HEADER_RETRY_USEC = 500_000  # ask a sensor without a header again this often
_POLL_S = 0.02  # longest wait for a message when no instant is due


def _now_usec() -> int:
    return time.time_ns() // 1000


class LatencyHistogram:
    """Latencies in 0.1 ms bins up to 10 s (fixed memory however long the run)."""

    BIN_USEC = 100
    BINS = 100_000

    def __init__(self):
        self.counts = np.zeros(self.BINS + 1, np.int64)
        self.n = 0

    def add(self, usec: float) -> None:
        self.counts[min(max(int(usec // self.BIN_USEC), 0), self.BINS)] += 1
        self.n += 1

    def percentile_ms(self, p: float) -> float | None:
        if not self.n:
            return None
        i = int(np.searchsorted(np.cumsum(self.counts), p / 100 * self.n))
        return (i + 0.5) * self.BIN_USEC / 1000


@dataclass
class LiveSummary(FuseSummary):
    rig: str = ""
    period_usec: float | None = None
    anchor: str | None = None  # the sensor whose first frames set the instants
    latency: LatencyHistogram = field(default_factory=LatencyHistogram)  # per instant
    wall_s: float = 0.0
    written: bool = False  # the output exists (opened at the first header; no header, no file)
    rebuilds: int = 0  # fusions rebuilt after a sensor's mapping changed (LiveFuser._rebuild)
    rebuild_s: float = 0.0  # the time they took (the fuser's thread waits meanwhile)

    def latency_ms(self) -> dict:
        return {"p50": self.latency.percentile_ms(50), "p99": self.latency.percentile_ms(99),
                "instants": self.latency.n}

    def as_dict(self) -> dict:
        """The run's figures as JSON-ready values (--stats)."""
        return {"kinfuse": "live_fuse_stats", "rig": self.rig, "instants": self.frames,
                "people": self.people, "wall_s": round(self.wall_s, 3),
                "period_usec": self.period_usec, "anchor": self.anchor,
                "latency_ms": self.latency_ms(), "rebuilds": self.rebuilds,
                "rebuild_s": round(self.rebuild_s, 3),
                "sensors": self.sensors,
                "warnings": self.warnings, "interrupted": self.interrupted}


def write_stats(path, summary: LiveSummary) -> None:
    import orjson

    from kinfuse.io.output import Output

    out = Output(str(path))
    try:
        out.file.write(orjson.dumps(summary.as_dict(), option=orjson.OPT_INDENT_2) + b"\n")
    except BaseException:
        out.abandon()
        raise
    out.commit()


class _Sensor:
    def __init__(self, name: str, index: int | None):
        self.name = name
        self.index = index  # in the fusion's sensors; None: not in the extrinsics
        self.tokens: dict[str, int] = {}  # live publisher ids -> when their token came
        self.ever_tokened: set[str] = set()  # publishers without a token are judged by silence
        self.headers: dict = {}  # publisher id (None: without one) -> (header, info, decoder)
        self.publisher: str | None = None  # whose frames are fused
        self.hosts: set[str] = set()
        self.clock: OffsetEstimator | None = None
        self.warm: list[tuple] = []  # (device usec, frame, sent, arrival) while learning
        self.live = False
        self.last_device: int | None = None
        self.last_k: int | None = None
        self.last_arrival: int | None = None
        self.header_asked = -10**18
        self.early: list[tuple] = []  # (payload, attachment, arrival) before their header
        self.counts: Counter = Counter()
        self.errors: dict[str, str] = {}  # first message per kind of bad input
        self.latency = LatencyHistogram()
        self.offsets: list[float] = []  # the clock's estimate at each admission (restarts)
        # the device times fused, as [first, last, frames] runs of consecutive frames (a run
        # ends at a frame not fused: late, missed, warm-up, a gap): which frames the output holds
        self.spans: list[list[int]] = []
        self.broken = True  # a frame was not fused since the last fused one
        self.period_usec: float | None = None  # device time between frames (from the warm-up)
        # how its device time maps to the fuser's clock: by arrivals, or corrected by what the
        # people's motion says (kinfuse.fuse.live_motion.decide); arrivals after a restart
        self.mapping: Mapping = ARRIVALS
        self.motion = None  # the last OffsetEstimate from motion, against the anchor
        self.time_offset_usec = 0  # its header's: device time + this is the rig's master clock
        self.history: deque = deque()  # [device usec, frame, sent, arrival] of the last frames
        self.lags: deque = deque(maxlen=30)  # arrival - its instant's time, the last frames
        self.missed_run = 0  # instants missed in a row (MISSED_IN_A_ROW)

    def restart(self, publisher: str | None) -> None:
        """A new publisher or a new device clock: learn the offset again."""
        if self.clock is not None:
            self.counts["restarts"] += 1
        self.publisher = publisher
        self.clock = None
        self.warm = []
        self.live = False
        self.last_device = self.last_k = None
        self.broken = True
        self.mapping = ARRIVALS
        self.motion = None
        self.history.clear()
        self.lags.clear()
        self.missed_run = 0

    def bad(self, kind: str, message: str) -> None:
        self.counts[kind] += 1
        self.broken = True
        self.errors.setdefault(kind, message)

    def alive(self) -> bool:
        return self.publisher in self.tokens or self.publisher not in self.ever_tokened


class _Instant:
    __slots__ = ("first_arrival", "frames")

    def __init__(self, arrival: int):
        self.first_arrival = arrival
        self.frames: dict[int, tuple] = {}  # sensor index -> (frame, sent usec, _Sensor)


class LiveFuser:
    """The state of one live fuse; `run()` drives it until stop() or `seconds`."""

    def __init__(self, session, rig: str, extrinsics: Extrinsics, output, fusion_options: dict,
                 max_wait_ms: float, seconds: float | None, publish_fused: bool,
                 stop: Callable[[], bool] | None, progress: Callable | None,
                 sink_factory: Callable | None = None):
        self.session = session
        self.rig = rig
        self.extrinsics = extrinsics
        self.sensors = extrinsics.sensors
        self.output = output
        self.options = fusion_options
        self.max_wait_usec = int(max_wait_ms * 1000)
        self.seconds = seconds
        self.publish_fused = publish_fused
        self.stop = stop
        self.progress = progress
        self.sink_factory = sink_factory
        self.sink = None  # anything with send(FusedFrame) and close() (the Foxglove server)
        self.sink_js = None
        if sink_factory is not None:  # at once, so that a port in use fails at start
            self._open_sink(K4ABT32)
        # queue.Queue, not SimpleQueue: with CPython 3.11's SimpleQueue, get(timeout) interrupted
        # by Ctrl-C went on waiting for good (seen in 2 runs of 5; none in 6 with Queue)
        self.queue: queue.Queue = queue.Queue()
        self.by_name: dict[str, _Sensor] = {}
        self.fusion = None
        self.writer = None
        self.js = None
        self.grid: InstantGrid | None = None
        self.grid_clock: OffsetEstimator | None = None  # the anchor's, while it keeps its clock
        self.pending: dict[int, _Instant] = {}
        self.emitted_k: int | None = None
        self.first_k: int | None = None  # the first instant written
        self.speed0_anchor: float | None = None
        self.summary = LiveSummary(output=str(output), matcher=fusion_options["matcher"], rig=rig)
        self.ids_seen: set[int] = set()
        self.used = np.zeros(len(self.sensors), np.int64)
        self.first_emit_wall: float | None = None
        self.started = False  # the start-up hold is over (START_HOLD_USEC)
        self.grid_made: int | None = None  # when the first sensor was admitted (fuser usec)
        self.motion: MotionRefiner | None = None  # made with the fusion (joint set known)
        self._holding = False  # the next instant waits only for a HOLD_MARGIN_USEC (_held)
        self._entities = []
        self._fused_pub = None
        self._fused_header = None

    # --- messages, on Zenoh's threads: only queued -------------------------------------------

    def _on_bodies(self, sample) -> None:
        att = sample.attachment
        self.queue.put(("frame", str(sample.key_expr), sample.payload.to_bytes(),
                        att.to_bytes() if att is not None else None, _now_usec()))

    def _on_header(self, sample) -> None:
        self.queue.put(("header", str(sample.key_expr), sample.payload.to_bytes(), None,
                        _now_usec()))

    def _on_reply(self, reply) -> None:
        if reply.ok is not None:
            self._on_header(reply.ok)

    def _on_token(self, sample) -> None:
        import zenoh

        kind = "token+" if sample.kind == zenoh.SampleKind.PUT else "token-"
        self.queue.put((kind, str(sample.key_expr), b"", None, _now_usec()))

    def _ask_header(self, sensor: str | None, now: int) -> None:
        if sensor is not None:
            s = self.by_name[sensor]
            if now - s.header_asked < HEADER_RETRY_USEC:
                return
            s.header_asked = now
        key = keys.header_key(self.rig, sensor) if sensor else keys.rig_pattern(self.rig,
                                                                                 "header")
        self.session.get(key, self._on_reply, timeout=2.0)

    # --- the loop ------------------------------------------------------------------------------

    def run(self) -> LiveSummary:
        s = self.session
        self._entities = [
            s.declare_subscriber(keys.rig_pattern(self.rig, "bodies"), self._on_bodies),
            s.declare_subscriber(keys.rig_pattern(self.rig, "header"), self._on_header),
            s.liveliness().declare_subscriber(keys.tokens_pattern(self.rig), self._on_token,
                                              history=True),
        ]
        self._ask_header(None, _now_usec())
        start = time.monotonic()
        try:
            while not self._done():
                self._step()
            self._flush_pending()
        finally:
            for e in reversed(self._entities):
                e.undeclare()
            if self._fused_pub is not None:
                self._fused_pub.undeclare()
                self._fused_header.undeclare()
        self.summary.wall_s = time.monotonic() - start
        return self._finish()

    def _done(self) -> bool:
        if self.stop is not None and self.stop():
            self.summary.interrupted = True
            return True
        return (self.seconds is not None and self.first_emit_wall is not None
                and time.monotonic() - self.first_emit_wall >= self.seconds)

    def _step(self) -> None:
        now = _now_usec()
        due = min((i.first_arrival + self.max_wait_usec for i in self.pending.values()),
                  default=now + int(_POLL_S * 1e6))
        if self.pending and (self._start_held(now) or self.speed0_anchor is not None):
            due = now + int(_POLL_S * 1e6)
        if self.pending and self._holding:  # held for a sensor just back: a short HOLD_MARGIN
            due = min(due, now + HOLD_MARGIN_USEC // 3)
        timeout = min(max((due - now) / 1e6, 0.0), _POLL_S)
        try:
            event = self.queue.get(timeout=timeout) if timeout > 0 else self.queue.get_nowait()
        except queue.Empty:
            event = None
        while event is not None:
            self._handle(*event)
            try:
                event = self.queue.get_nowait()
            except queue.Empty:
                event = None
        self._emit_ready(_now_usec())
        self._refine(_now_usec())

    def _sensor(self, name: str) -> _Sensor:
        s = self.by_name.get(name)
        if s is None:
            index = self.sensors.index(name) if name in self.sensors else None
            s = self.by_name[name] = _Sensor(name, index)
        return s

    def _handle(self, kind: str, key: str, payload: bytes, att, arrival: int) -> None:
        name = keys.sensor_of(key)
        if name == keys.FUSED or not name:
            return
        s = self._sensor(name)
        if kind == "frame":
            self._frame(s, payload, att, arrival)
        elif kind == "header":
            self._header(s, key, payload)
        elif kind == "token+":
            self._token_up(s, keys.publisher_of(key), arrival)
        else:
            self._token_down(s, keys.publisher_of(key))

    def _token_up(self, s: _Sensor, pub: str, now: int) -> None:
        s.tokens[pub] = now
        _log.info("sensor %s: publisher %s joined", s.name, pub)
        s.ever_tokened.add(pub)
        if s.publisher is not None and s.publisher != pub and s.publisher in s.tokens:
            s.bad("other_publisher", f"sensor {s.name}: a second publisher ({pub}) while "
                  f"{s.publisher} publishes it")
        elif s.publisher != pub:
            s.restart(pub)
        if pub not in s.headers:
            s.header_asked = -10**18
            self._ask_header(s.name, now)

    def _token_down(self, s: _Sensor, pub: str) -> None:
        s.tokens.pop(pub, None)
        _log.info("sensor %s: publisher %s left", s.name, pub)
        if pub == s.publisher:
            s.live = False  # no longer waited for; its frames already in instants stay
            s.counts["vanished"] += 1
            if s.tokens:  # a second publisher of the name takes over
                s.restart(next(iter(s.tokens)))

    def _header(self, s: _Sensor, key: str, payload: bytes) -> None:
        try:
            header, info = wire.parse_header(key, payload)
        except FormatError as e:
            s.bad("bad_header", str(e))
            return
        if info.sensor != s.name:
            s.bad("bad_header", f"{key}: header names sensor {info.sensor!r}")
            return
        pub = header.get("publisher") if isinstance(header.get("publisher"), str) else None
        if isinstance(header.get("host"), str):
            s.hosts.add(header["host"])
        if pub in s.headers and s.headers[pub][0] == header:
            return  # the put and the query's answer: the same header twice
        if self.js is None and s.index is not None:
            self._start(info.joint_set)
        s.headers[pub] = (header, info, wire.FrameDecoder(info, keys.bodies_key(self.rig, s.name)))
        early, s.early = s.early, []
        for entry in early:  # in the order they came, with the times they came
            self._decode(s, *entry)

    def _start(self, js) -> None:
        """The first header fixes the joint set: the fusion and the output open now."""
        self.js = js
        o = self.options
        self.fusion = build_fusion(self.extrinsics, self.sensors, js, o["matcher"], o["isolated"],
                                   o["weights"], o["area"], o["min_distance_mm"],
                                   o["max_range_mm"], paper_exact=o["paper_exact"])
        header = {**self.fusion.header, "rig": self.rig, "clock": "fuser"}
        self.motion = MotionRefiner(js, [self.extrinsics.sensor_to_world[s] for s in self.sensors])
        if str(self.output).lower().endswith(".mcap"):
            # its kinfuse.clock record says the clock instead: log times are the timestamps,
            # the fuser's wall clock in UTC microseconds
            from kinfuse.io.fused import WallClock

            self.writer = open_writer(
                self.output, js, self.sensors, self.extrinsics,
                {k: v for k, v in header.items() if k != "clock"},
                clock=WallClock(0, 0, "fuse --subscribe (timestamps: the fuser's UTC clock)",
                                payload_time="utc"),
                annotate=o.get("annotate"))
        else:
            self.writer = open_writer(self.output, js, self.sensors, self.extrinsics, header,
                                      annotate=o.get("annotate"))
        if self.sink is not None and self.sink_js is not js:  # the rig's joint set differs
            self.sink.close()
            self.sink = None
            self._open_sink(js)
        if self.publish_fused:
            head = orjson_dumps(fused_header_record(js, self.sensors, **header))
            fkey = keys.fused_header_key(self.rig)
            self._fused_header = self.session.declare_queryable(
                fkey, lambda q: q.reply(fkey, head))
            self.session.put(fkey, head)
            import zenoh

            self._fused_pub = self.session.declare_publisher(
                keys.fused_key(self.rig), express=True,
                congestion_control=zenoh.CongestionControl.BLOCK)

    def _open_sink(self, js) -> None:
        self.sink = self.sink_factory(self.extrinsics.sensor_to_world, js)
        self.sink_js = js

    def _frame(self, s: _Sensor, payload: bytes, att, arrival: int) -> None:
        s.counts["received"] += 1
        self._decode(s, payload, att, arrival)

    def _decode(self, s: _Sensor, payload: bytes, att, arrival: int) -> None:
        if s.index is None:
            s.bad("not_in_extrinsics", f"sensor {s.name} is not in the extrinsics (it has "
                  f"{', '.join(self.sensors)}): its frames are dropped")
            return
        pub, sent = wire.parse_attachment(att)
        if pub is None:
            # the attachment is optional (docs/live.md): a frame that names no publisher is
            # the sensor's, from whoever publishes it (its token, or its first frames)
            pub = s.publisher
        elif pub != s.publisher:
            if s.publisher is not None and s.alive():
                s.bad("other_publisher", f"sensor {s.name}: frames from a second publisher "
                      f"({pub}, by their attachment) while {s.publisher} publishes it: dropped")
                return
            s.restart(pub)
        entry = s.headers.get(pub)
        if entry is None:  # a header without "publisher" (optional too) is anyone's; frames
            # naming nobody (no attachment, no token) take the sensor's one header
            entry = s.headers.get(None) or (next(iter(s.headers.values()))
                                            if pub is None and len(s.headers) == 1 else None)
        if entry is None:
            if len(s.early) < EARLY_FRAMES:
                s.early.append((payload, att, arrival))
            else:
                s.counts["no_header"] += 1
                s.broken = True
            self._ask_header(s.name, arrival)
            return
        header, info, decoder = entry
        if info.joint_set is not self.js:
            s.bad("joint_set", f"sensor {s.name}: joint set {info.joint_set.name}, the rig's is "
                  f"{self.js.name}: its frames are dropped")
            return
        try:
            frame = decoder.decode(payload)
        except FormatError as e:
            s.bad("malformed", str(e))
            return
        self._place(s, header, frame, sent if sent is not None else arrival, arrival)

    def _place(self, s: _Sensor, header: dict, frame, sent: int, arrival: int) -> None:
        d = int(frame.timestamp_usec)
        # frames delivered late (a stalled tracker, a backlog) keep their device time's steps;
        # a new clock (a reset device, a looping replay) does not
        step = None if s.last_device is None else d - s.last_device
        if s.clock is not None and s.clock.jumped(d, arrival) and not (
                step is not None and 0 < step <= MAX_DEVICE_STEP_USEC):
            if s.last_device is not None and d <= s.last_device:
                s.bad("backwards", f"sensor {s.name}: time went back from {s.last_device} to "
                      f"{d} usec (a looping replay or a reset clock): offset learnt again")
            s.counts["clock_jumps"] += 1
            _log.info("sensor %s: its clock jumped (%s -> %d usec): learning its offset again",
                      s.name, s.last_device, d)
            s.restart(s.publisher)  # a new device clock: learn it again
        elif s.last_device is not None and d <= s.last_device:
            s.bad("backwards", f"sensor {s.name}: timestamp {d} after {s.last_device} (time "
                  "went backwards): dropped")
            return
        if s.clock is None:
            s.clock = self._clock_for(header, d, arrival)
            offset = header.get("time_offset_usec", 0)
            s.time_offset_usec = offset if type(offset) is int and abs(offset) < 10**16 else 0
        s.clock.add(d, arrival)
        s.last_arrival = arrival
        s.last_device = d
        if s.live:
            self._slot(s, d, frame, sent, arrival)
            return
        s.warm.append((d, frame, sent, arrival))
        if len(s.warm) < WARMUP_FRAMES:
            return
        self._admit(s, arrival)
        # the warm-up frames too, now that the offset is known: on instants not yet written
        # (at the start, every sensor's first frames; after a restart they are mostly past)
        for entry in s.warm:
            self._slot(s, *entry, warm=True)
        s.warm = []

    def _slot(self, s: _Sensor, d: int, frame, sent: int, arrival: int,
              warm: bool = False) -> None:
        """A live sensor's frame onto its instant (pending), or counted late / duplicate."""
        if s.clock is self.grid_clock:
            self.grid.follow(s.clock.value)
        k = self.grid.nearest(self._rig_usec(s, d))
        s.history.append([d, frame, sent, arrival])
        while d - s.history[0][0] > HISTORY_USEC:
            s.history.popleft()
        s.lags.append(arrival - self.grid.snap_usec(k))
        s.missed_run = 0
        if self.emitted_k is not None and k <= self.emitted_k:
            s.counts["warmup" if warm else "late"] += 1
            s.broken = True
            s.last_k = k if s.last_k is None else max(s.last_k, k)
            return
        if s.last_k is not None and k <= s.last_k:
            s.counts["duplicate"] += 1  # two frames on one instant: the first is kept
            s.broken = True
            return
        s.last_k = k
        inst = self.pending.get(k)
        if inst is None:
            inst = self.pending[k] = _Instant(arrival)
        inst.frames[s.index] = (frame, sent, s)
        if frame.n_bodies and self.motion is not None:
            self.motion.add(s.index, arrival, d, frame)

    def _refine(self, now: int) -> None:
        """Take a finished motion estimate (applying it where it moves a sensor by more than a
        frame) and start the next when due: off this thread, so the fuser never waits."""
        m = self.motion
        if m is None or self.grid is None:
            return
        result = m.poll()
        if result and "error" in result:
            self.summary.warnings.append(f"the offsets from motion failed: {result['error']}")
            self.motion = None
            return
        by_index = {s.index: s for s in self.by_name.values() if s.index is not None}
        for i, est in (result or {}).items():
            s = by_index.get(i)
            if s is None or s.clock is None or s.name == self.summary.anchor:
                continue
            previous, s.motion = s.motion, est
            new = decide(est, previous, s.mapping, self._device_gap(s), self.grid.period_usec)
            if new.mode != s.mapping.mode or new.mode == "motion" and new != s.mapping:
                before = s.mapping
                s.mapping = new
                s.counts["motion_corrections" if new.mode != "arrivals"
                         else "corrections_undone"] += 1
                moved = self._moved(s, before)
                _log.info("sensor %s: mapped by %s (%+.1f ms on its arrivals; motion says "
                          "%+.1f)%s", s.name, "its device clock" if new.mode == "device" else
                          new.mode, self._applied(s) / 1000, est.error_usec / 1000,
                          ": fusion rebuilt on its new instants" if moved else "")
                if moved:
                    self._rebuild()
        if not m.due(now):
            return
        anchor = self.by_name.get(self.summary.anchor)
        mapping = {s.index: (s.name, s.clock.speed, s.clock.value)
                   for s in by_index.values() if s.live and s.clock is not None
                   and s.clock.value is not None and s.clock.fixed_usec is None}
        if anchor is not None and anchor.index in mapping:
            m.start(now, mapping, anchor.index, self.grid.period_usec)

    def _rig_usec(self, s: _Sensor, d: int) -> float:
        """Device time d of sensor s on the fuser's clock, by its mapping."""
        if s.mapping.mode == "device":
            gap = self._device_gap(s)
            if gap is not None:
                return s.clock.device_to_rig(d) + gap
        return s.clock.device_to_rig(d) + (s.mapping.correction_usec
                                           if s.mapping.mode == "motion" else 0.0)

    def _device_gap(self, s: _Sensor) -> float | None:
        """What the headers' device clocks add to s's arrival mapping: its device time plus its
        header's time_offset_usec taken as the anchor's (as a file fuse takes them), through
        the anchor's arrival offset. None when it cannot be said (no anchor clock, a replay at
        another speed, speed 0)."""
        anchor = self.by_name.get(self.summary.anchor)
        a, c = (anchor.clock if anchor is not None else None), s.clock
        if (a is None or c is None or a is not self.grid_clock or a.value is None
                or c.value is None or a.speed != c.speed or not c.speed):
            return None
        return (a.value - c.value) + (s.time_offset_usec - anchor.time_offset_usec) / c.speed

    def _applied(self, s: _Sensor) -> float:
        """The fuser usec that s's mapping adds to its arrivals (0 by arrivals)."""
        if s.mapping.mode == "arrivals" or s.clock is None or s.last_device is None:
            return 0.0
        return self._rig_usec(s, s.last_device) - s.clock.device_to_rig(s.last_device)

    def _moved(self, s: _Sensor, before: Mapping) -> bool:
        """Whether s's kept frames land on other instants than under mapping `before`."""
        now = s.mapping
        for entry in s.history:
            s.mapping = before
            k0 = self.grid.nearest(self._rig_usec(s, entry[0]))
            s.mapping = now
            if self.grid.nearest(self._rig_usec(s, entry[0])) != k0:
                return True
        return False

    def _rebuild(self) -> None:
        """A sensor's mapping changed: a new fusion (matcher, tracks, ids) fed every kept frame
        on its instant under the mappings now, the instants already written fused again (not
        written), the others pending again: from here on the output is what a file fuse of the
        same streams gives (the kept window permitting; ids may change once, here)."""
        started = time.perf_counter()
        o = self.options
        self.fusion = build_fusion(self.extrinsics, self.sensors, self.js, o["matcher"],
                                   o["isolated"], o["weights"], o["area"], o["min_distance_mm"],
                                   o["max_range_mm"], paper_exact=o["paper_exact"])
        by_k: dict[int, dict[int, tuple]] = {}
        first: dict[int, int] = {}
        for s in self.by_name.values():
            if s.index is None or not s.live or s.clock is None:
                continue
            s.last_k = None
            for d, frame, sent, arrival in s.history:
                k = self.grid.nearest(self._rig_usec(s, d))
                slot = by_k.setdefault(k, {})
                if s.index not in slot:  # two frames on one instant: the first
                    slot[s.index] = (frame, sent, s)
                    first[k] = min(first.get(k, arrival), arrival)
                s.last_k = k if s.last_k is None else max(s.last_k, k)
        if by_k and self.first_k is not None and min(by_k) > self.first_k and self.ids_seen:
            # the kept frames start after the run did: a file fuse of them is not the run's,
            # and its ids would reuse ones already written for other people: new ids go on
            # from the highest written
            for name in ("next_id", "next_label"):
                if hasattr(self.fusion.matcher, name):
                    setattr(self.fusion.matcher, name, max(self.ids_seen) + 1)
        scratch = FuseSummary(output="", matcher=o["matcher"])
        used = np.zeros(len(self.sensors), np.int64)
        self.pending = {}
        for k in sorted(by_k):
            if self.emitted_k is not None and k <= self.emitted_k:
                slot = by_k[k]
                frames = [(i, slot[i][0]) for i in sorted(slot) if slot[i][0].n_bodies]
                obs, frames = observe(frames, self.fusion.poses, self.fusion.filt,
                                      self.js.n_joints)
                fuse_observed(self.grid.time(k), obs, frames, self.fusion, scratch, set(), used)
            else:
                inst = self.pending[k] = _Instant(first[k])
                inst.frames = dict(by_k[k])
        self.summary.rebuilds += 1
        self.summary.rebuild_s += time.perf_counter() - started

    def _clock_for(self, header: dict, d: int, arrival: int) -> OffsetEstimator:
        speed = header.get("speed", 1.0)
        speed = float(speed) if isinstance(speed, (int, float)) and 0 <= speed <= 1e6 else 1.0
        if speed > 0:
            return OffsetEstimator(speed)
        # a replay as fast as possible: the recording's one clock, anchored at the first arrival
        offset = header.get("time_offset_usec", 0)
        if self.speed0_anchor is None:
            self.speed0_anchor = arrival - d - offset
        return OffsetEstimator(0.0, fixed_usec=self.speed0_anchor + offset)

    def _admit(self, s: _Sensor, now: int) -> None:
        devices = [w[0] for w in s.warm]
        period = frame_period_usec(devices, s.clock.speed)
        s.period_usec = period * (s.clock.speed or 1.0) if period else None
        if self.grid is None:
            period = period or 33_333.0
            self.grid = InstantGrid(s.clock.device_to_rig(devices[-1]), period,
                                    period * (s.clock.speed or 1.0))
            self.grid_clock = s.clock
            self.grid_made = now
            self.summary.period_usec = self.grid.period_usec
            self.summary.anchor = s.name
        s.live = True
        s.last_k = None
        s.offsets.append(s.clock.value)
        _log.info("sensor %s: live (offset learnt from %d frames%s)", s.name, len(devices),
                  f", {1e6 / s.period_usec:.1f} fps" if s.period_usec else "")
        if self.motion is not None:
            self.motion.clear(s.index)  # frames of an earlier clock map no longer

    # --- output --------------------------------------------------------------------------------

    def _waited(self, s: _Sensor, now: int) -> bool:
        return (s.live and s.alive() and s.last_arrival is not None
                and now - s.last_arrival <= STALE_USEC and s.missed_run < MISSED_IN_A_ROW)

    def _held(self, s: _Sensor, k: int, now: int) -> bool:
        """Whether instant k still waits for live sensor s that is not waited for (stalled or
        just back): until its usual lag after the instant, plus HOLD_MARGIN_USEC."""
        if not (s.live and s.alive() and s.lags and s.index is not None):
            return False
        lag = float(np.median(s.lags))
        return now < self.grid.snap_usec(k) + lag + HOLD_MARGIN_USEC

    def _start_held(self, now: int) -> bool:
        """Whether the first instant still waits for a sensor that is warming up."""
        if self.started:
            return False
        if self.grid_made is not None and now - self.grid_made < START_HOLD_USEC and any(
                s.index is not None and not s.live and s.alive() and (
                    s.warm or s.tokens or s.headers) and (
                    s.last_arrival is None or now - s.last_arrival <= STALE_USEC)
                for s in self.by_name.values()):
            return True
        self.started = True
        return False

    def _emit_ready(self, now: int) -> None:
        if self.pending and self._start_held(now):
            return
        while self.pending:
            k = min(self.pending)
            inst = self.pending[k]
            waited = [s for s in self.by_name.values() if self._waited(s, now)]
            complete = all(s.index in inst.frames or (s.last_k is not None and s.last_k > k)
                           for s in waited) and not any(
                s.index not in inst.frames and (s.last_k is None or s.last_k <= k)
                and self._held(s, k, now)
                for s in self.by_name.values() if s not in waited)
            # a replay as fast as possible (speed 0) has no real time to keep up with: its
            # instants wait for every sensor still sending (STALE_USEC), not max_wait
            if not complete and (self.speed0_anchor is not None
                                 or now < inst.first_arrival + self.max_wait_usec):
                self._holding = bool(waited) and all(
                    s.index in inst.frames or (s.last_k is not None and s.last_k > k)
                    for s in waited)
                return
            self._holding = False
            del self.pending[k]
            self._emit(k, inst, waited)

    def _flush_pending(self) -> None:
        for k in sorted(self.pending):
            self._emit(k, self.pending.pop(k), [])

    def _emit(self, k: int, inst: _Instant, waited) -> None:
        t = self.grid.time(k)
        order = sorted(inst.frames)
        frames = [(i, inst.frames[i][0]) for i in order if inst.frames[i][0].n_bodies]
        obs, frames = observe(frames, self.fusion.poses, self.fusion.filt, self.js.n_joints)
        frame, _ = fuse_observed(t, obs, frames, self.fusion, self.summary, self.ids_seen,
                                 self.used)
        # what maps the instant back to device time (docs/live.md): each sensor's own timestamp
        frame.device_usec = {self.sensors[i]: int(inst.frames[i][0].timestamp_usec)
                             for i in order}
        self.writer.write(frame)
        self.writer.flush()  # the frame out at once (MCAP: its own chunk)
        frame = getattr(self.writer, "annotated", None) or frame  # with --surfaces' fields
        line = None
        if self._fused_pub is not None:
            line = frame_line(frame).rstrip(b"\n")
            self._fused_pub.put(line)
        if self.sink is not None:
            self.sink.send(frame)
        written = _now_usec()
        self.emitted_k = k
        if self.first_k is None:
            self.first_k = k
        if self.first_emit_wall is None:
            self.first_emit_wall = time.monotonic()
        self.summary.latency.add(written - max(inst.frames[i][1] for i in order))
        for i in order:
            f, sent, s = inst.frames[i]
            s.counts["used"] += 1
            s.latency.add(written - sent)
            _extend_spans(s, int(f.timestamp_usec))
        for s in waited:
            if s.index not in inst.frames:
                s.counts["missed"] += 1
                s.missed_run += 1
                s.broken = True
        if self.progress is not None and self.summary.frames % 30 == 0:
            n = frame.n_people
            self.progress(self.summary.frames, None, f"{n} {'person' if n == 1 else 'people'}")

    def _finish(self) -> LiveSummary:
        summary = self.summary
        summary.people = len(self.ids_seen)
        if self.writer is not None:
            summary.warnings.extend(self.writer.commit() or ())  # an annotating writer's
            summary.written = True
        for name, s in sorted(self.by_name.items()):
            c = s.counts
            if s.early:  # their header never came
                c["no_header"] += len(s.early)
                s.early = []
            info = {k: int(v) for k, v in c.items()}
            info.update(bodies_used=int(self.used[s.index]) if s.index is not None else 0,
                        hosts=sorted(s.hosts), fused_spans_device_usec=s.spans,
                        latency_ms={"p50": s.latency.percentile_ms(50),
                                    "p99": s.latency.percentile_ms(99)})
            anchor = self.by_name.get(summary.anchor)
            if s.clock is not None and s.clock.value is not None and anchor is not None \
                    and anchor.clock is not None:
                # relative to the anchor's clock: what a device clock offset means
                speed = s.clock.speed or 1.0
                info["offset_usec"] = int(round((s.clock.value - anchor.clock.value) * speed))
                est = s.motion
                if est is not None:  # device usec, as offset_usec
                    info["motion"] = {
                        "offset_usec": None if est.error_usec is None else
                        int(round(info["offset_usec"] + est.error_usec * speed)),
                        "applied_usec": int(round(self._applied(s) * speed)),
                        "mapping": s.mapping.mode,
                        "pairs": est.pairs, "contrast_mm": round(est.contrast_mm, 1),
                        "confident": confident(est), "reason": est.reason,
                        "estimates": self.motion.runs if self.motion is not None else 0}
                if -self._applied(s) > self.max_wait_usec:  # frames of earlier instants
                    summary.warnings.append(
                        f"sensor {name}: by the people's motion its frames come "
                        f"{-self._applied(s) / 1000:.0f} ms after the anchor's, more than "
                        f"--max-wait-ms {self.max_wait_usec / 1000:g}: {c['late']} came late; "
                        "raise --max-wait-ms to fuse them on time")
            summary.sensors[name] = info
            for kind, message in s.errors.items():
                summary.warnings.append(f"{message} ({c[kind]} message(s))" if c[kind] > 1
                                        else message)
            if c["no_header"] and not s.headers:
                summary.warnings.append(
                    f"sensor {name}: {c['no_header']} frames dropped before its header arrived "
                    f"(no answer from {keys.header_key(self.rig, name)})")
        if not self.by_name:
            summary.warnings.append(f"nothing heard from rig {self.rig!r} "
                                    f"({keys.rig_pattern(self.rig, 'bodies')})")
        elif summary.frames == 0:
            summary.warnings.append("no output frames: no sensor of the rig was fused")
        return summary


def _extend_spans(s: _Sensor, d: int) -> None:
    """Count device time d fused into s.spans: the run goes on unless a frame was dropped or
    skipped since its last one (more than 1.5 frame periods of device time between them)."""
    last = s.spans[-1] if s.spans else None
    if (last is not None and not s.broken and s.period_usec is not None
            and d - last[1] <= 1.5 * s.period_usec):
        last[1] = d
        last[2] += 1
    elif len(s.spans) < MAX_SPANS:
        s.spans.append([d, d, 1])
    s.broken = False


def orjson_dumps(obj) -> bytes:
    import orjson

    return orjson.dumps(obj, option=orjson.OPT_SERIALIZE_NUMPY)


def fuse_live(rig: str, extrinsics, output="-", matcher: str = "tracked", listen=(),
              connect=(), max_wait_ms: float = 50.0, seconds: float | None = None,
              publish_fused: bool = False, area=None, min_distance_mm: float = 500.0,
              max_range_mm: float | None = 6000.0, isolated: str | None = None, weights=None,
              paper_exact: bool = False, stop: Callable[[], bool] | None = None,
              progress: Callable | None = None, sink_factory: Callable | None = None,
              stats=None, annotate=None) -> LiveSummary:
    """Fuse rig `rig` live into `output` (fused JSONL file, "-", or .mcap) until stop() or
    `seconds` after the first fused instant; `stats`: a JSON file for the figures of the run
    (LiveSummary.as_dict). sink_factory(sensor_to_world, joint_set), when given, makes a second
    consumer of every fused frame (.send(frame), .close(); `fuse --foxglove`'s server): at start
    for k4abt32, again should the rig's first header say another joint set. annotate: a hook
    adding per-body fields (kinfuse.fuse.pipeline.open_writer)."""
    from kinfuse.fuse.filters import as_polygon, read_area
    from kinfuse.transport.session import open_session

    keys.check_name(rig, "rig")
    isolated = check_options(matcher, paper_exact, isolated, None, 50.0, 60.0,
                             min_distance_mm, max_range_mm)
    if not 0 <= max_wait_ms <= 60_000:
        raise UsageError(f"--max-wait-ms must be a number from 0 to 60000, got {max_wait_ms}")
    if seconds is not None and not 0 < seconds <= 1e7:
        raise UsageError(f"--seconds must be a number from 0 to 1e7, got {seconds}")
    if not isinstance(extrinsics, Extrinsics):
        extrinsics = read_extrinsics(extrinsics)
    if area is not None:
        area = read_area(area) if not hasattr(area, "shape") else as_polygon(area)
    for path in (output, stats):
        if path is not None and str(path) != "-":
            check_target(str(path))
    options = dict(matcher=matcher, isolated=isolated, weights=weights, area=area,
                   min_distance_mm=min_distance_mm, max_range_mm=max_range_mm,
                   paper_exact=paper_exact, annotate=annotate)
    with open_session(listen, connect) as session:
        fuser = None
        try:
            fuser = LiveFuser(session, rig, extrinsics, output, options, max_wait_ms, seconds,
                              publish_fused, stop, progress, sink_factory)
            summary = fuser.run()
            if stats is not None:
                write_stats(stats, summary)
            return summary
        except BaseException:
            if fuser is not None and fuser.writer is not None:
                fuser.writer.abandon()
            raise
        finally:
            if fuser is not None and fuser.sink is not None:
                fuser.sink.close()
