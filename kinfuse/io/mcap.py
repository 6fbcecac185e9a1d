"""MCAP captures: several sensors' body streams, factory calibrations and depth in one file.

Per sensor, all with json message encoding and jsonschema schemas (Foxglove opens the file):
- `/<sensor>/bodies`, schema `kinfuse.BodyFrame`: each payload is exactly one body-stream JSONL
  frame record; channel metadata carries joint_set, frame, units and time_offset_usec.
- `/<sensor>/calibration`, schema `kinfuse.AzureKinectCalibration`: the factory calibration.json,
  once, at the sensor's first frame time.
- `/<sensor>/depth` (optional), schema `foxglove.RawImage`: encoding 16UC1 (little-endian mm),
  data base64 as the JSON encoding of Foxglove schemas requires.
Clock: the payloads keep device time (`timestamp_usec`, the RawImage `timestamp`). Log time (and
publish time) is a real date when the session's wall-clock start is given (`start_time_utc`,
session.json's, when the session's first frame was taken): per sensor, that start plus the
sensor's device time since its first frame (`first_timestamp_usec`, else its first message), so
that Foxglove shows the recording's date and lines it up with anything else recorded then. Without
a start, log time is device time in ns. The metadata record "kinfuse.clock" says which clock
(`log_time`: `utc` or `device`) and, with a start, each sensor's device time at it; the fused
MCAP of a capture takes its clock from there. Channels of different sensors run on different
device clocks, so readers take each sensor's messages in file order and payload device time,
never log time.

Writing goes to `<path>.partial`, renamed when finished. Chunks are flushed whenever any sensor's
device time has advanced `flush_interval_usec` since the last flush, so a crash loses about that
much; a file cut short (no footer) is read up to the damage with a warning.
"""

from __future__ import annotations

import base64
import struct
from collections.abc import Iterator

import numpy as np
import orjson

from kinfuse.errors import FormatError
from kinfuse.io.base import BodyStream, StreamInfo
from kinfuse.io.bodies_jsonl import frame_from_record, frame_line
from kinfuse.io.body_lines import BodyLineParser
from kinfuse.io.output import Output
from kinfuse.io.values import as_timestamp
from kinfuse.skeleton import K4ABT32, BodyFrame, JointSet, joint_set

BODIES_SCHEMA = "kinfuse.BodyFrame"
CALIBRATION_SCHEMA = "kinfuse.AzureKinectCalibration"
RAW_IMAGE_SCHEMA = "foxglove.RawImage"
_MAGIC = b"\x89MCAP0\r\n"
_KINDS = ("bodies", "calibration", "depth")

_NUMBER_ARRAY = {"type": "array", "items": {"type": "number"}}
BODY_FRAME_JSONSCHEMA = {
    "title": BODIES_SCHEMA,
    "description": "All bodies one sensor tracked at one instant (kinfuse body-stream record).",
    "type": "object",
    "required": ["timestamp_usec", "bodies"],
    "properties": {
        "timestamp_usec": {"type": "integer", "description": "device time, microseconds"},
        "frame_id": {"type": "integer"},
        "bodies": {"type": "array", "items": {
            "type": "object",
            "required": ["body_id", "joint_positions"],
            "properties": {
                "body_id": {"type": "integer"},
                "joint_positions": {"type": "array", "items": _NUMBER_ARRAY,
                                    "description": "[x, y, z] mm per joint"},
                "joint_orientations": {"type": "array", "items": _NUMBER_ARRAY,
                                       "description": "[w, x, y, z] per joint"},
                "joint_confidences": {"type": "array", "items": {"type": "integer"},
                                      "description": "0 none, 1 low, 2 medium, 3 high"},
            },
        }},
    },
}
CALIBRATION_JSONSCHEMA = {
    "title": CALIBRATION_SCHEMA,
    "description": "Azure Kinect factory calibration (the device's calibration.json).",
    "type": "object",
    "properties": {"CalibrationInformation": {"type": "object"}},
}
RAW_IMAGE_JSONSCHEMA = {
    "title": RAW_IMAGE_SCHEMA,
    "description": "A raw image (Foxglove RawImage in its JSON encoding).",
    "type": "object",
    "properties": {
        "timestamp": {"type": "object", "properties": {
            "sec": {"type": "integer", "minimum": 0},
            "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}},
        "frame_id": {"type": "string"},
        "width": {"type": "integer", "minimum": 0},
        "height": {"type": "integer", "minimum": 0},
        "encoding": {"type": "string"},
        "step": {"type": "integer", "minimum": 0},
        "data": {"type": "string", "contentEncoding": "base64"},
    },
}


def utc_text_ns(text: str) -> int:
    """ISO 8601 text (Z or an offset; naive means UTC) -> Unix ns, to the microsecond."""
    from datetime import datetime, timezone

    t = datetime.fromisoformat(str(text).strip().replace("Z", "+00:00"))
    if t.tzinfo is None:
        t = t.replace(tzinfo=timezone.utc)
    return int(round(t.timestamp() * 1e6)) * 1000


def utc_ns_text(ns: int) -> str:
    from datetime import datetime, timedelta, timezone

    t = datetime(1970, 1, 1, tzinfo=timezone.utc) + timedelta(microseconds=int(ns) // 1000)
    return t.isoformat(timespec="microseconds").replace("+00:00", "Z")


def _topic(sensor: str, kind: str) -> str:
    return f"/{sensor}/{kind}"


def _split_topic(topic: str) -> tuple[str, str] | None:
    head, _, kind = topic.rpartition("/")
    if kind in _KINDS and head.startswith("/") and len(head) > 1:
        return head[1:], kind
    return None


class McapCaptureWriter:
    """Write a capture MCAP; a context manager (atomic: `<path>.partial`, renamed on success).

    add_sensor() every sensor first, then write_bodies() / write_depth() in any interleaving.
    """

    def __init__(self, path, chunk_size: int = 256 * 1024, flush_interval_usec: int = 1_000_000,
                 start_time_utc: str | None = None, clock_source: str = "session start"):
        """start_time_utc: ISO 8601 UTC of the session's first frame (session.json's
        start_time_utc) for log times in real dates; None keeps device time as log time.
        clock_source: where that start comes from (goes into the kinfuse.clock metadata)."""
        from mcap.writer import CompressionType, Writer

        from kinfuse import __version__

        self.path = str(path)
        if self.path == "-":
            raise ValueError("an MCAP capture needs a seekable file, not stdout")
        self.out = Output(self.path, keep_partial=True)  # a crash keeps the chunks written
        self.writer = Writer(self.out.file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        # a custom profile (json + jsonschema, log time = device time), as the fused MCAP says
        self.writer.start(profile="kinfuse", library=f"kinfuse {__version__}")
        self.start_utc_ns = None if start_time_utc is None else utc_text_ns(start_time_utc)
        self.start_time_utc = start_time_utc
        self.clock_source = clock_source
        self._anchor_usec: dict[str, int] = {}  # per sensor: its device time at the session start
        self.flush_interval_usec = flush_interval_usec
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        self._sequence: dict[int, int] = {}
        self._pending_calibration: dict[str, bytes] = {}
        self._joint_sets: dict[str, JointSet] = {}
        self._latest_usec: dict[str, int] = {}  # per sensor: last device time written
        self._flushed_usec: dict[str, int] = {}  # per sensor: its device time at the last flush
        self._finished = False

    def _schema(self, name: str, schema: dict) -> int:
        if name not in self._schemas:
            self._schemas[name] = self.writer.register_schema(
                name, "jsonschema", orjson.dumps(schema, option=orjson.OPT_SORT_KEYS))
        return self._schemas[name]

    def _channel(self, sensor: str, kind: str, schema_id: int, metadata: dict | None = None):
        key = (sensor, kind)
        if key not in self._channels:
            self._channels[key] = self.writer.register_channel(
                _topic(sensor, kind), "json", schema_id, metadata or {})
        return self._channels[key]

    def add_sensor(self, sensor: str, calibration_json: bytes | None = None,
                   joint_set_: JointSet = K4ABT32, frame: str = "depth_camera",
                   time_offset_usec: int = 0, first_timestamp_usec: int | None = None) -> None:
        """Declare a sensor: its body channel, and its factory calibration if known.
        first_timestamp_usec: its device time when the session started (default: its first
        message's), the instant its log times count from when there is a start_time_utc."""
        if sensor in self._joint_sets:
            raise ValueError(f"sensor {sensor!r} added twice")
        if not sensor or sensor != sensor.strip("/ "):
            raise ValueError(f"bad sensor id {sensor!r} (topics are /<sensor>/bodies)")
        self._joint_sets[sensor] = joint_set_
        if first_timestamp_usec is not None:
            self._anchor_usec[sensor] = int(first_timestamp_usec)
        metadata = {"joint_set": joint_set_.name, "frame": frame, "units": "mm",
                    "time_offset_usec": str(int(time_offset_usec))}
        schema = self._schema(BODIES_SCHEMA, BODY_FRAME_JSONSCHEMA)
        self._channel(sensor, "bodies", schema, metadata)
        if calibration_json is not None:
            try:
                orjson.loads(calibration_json)
            except orjson.JSONDecodeError as e:
                raise ValueError(f"sensor {sensor!r}: calibration is not JSON ({e})") from None
            self._channel(sensor, "calibration",
                          self._schema(CALIBRATION_SCHEMA, CALIBRATION_JSONSCHEMA))
            # Written with the sensor's first frame so that it does not stretch the timeline
            # back to device time 0.
            self._pending_calibration[sensor] = bytes(calibration_json)

    def sensor_started(self, sensor: str, first_timestamp_usec: int) -> None:
        """The sensor's device time when the session started (its first capture), if
        add_sensor was not told: its log times count from there."""
        self._sensor(sensor)
        self._anchor_usec.setdefault(sensor, int(first_timestamp_usec))

    def _add(self, sensor: str, kind: str, channel: int, timestamp_usec: int, data: bytes):
        if timestamp_usec < 0:
            raise ValueError(f"sensor {sensor!r}: negative device time {timestamp_usec} us")
        log_time = self._log_ns(sensor, int(timestamp_usec))
        calibration = self._pending_calibration.pop(sensor, None)
        if calibration is not None:
            self._message(self._channels[(sensor, "calibration")], log_time, calibration)
        self._message(channel, log_time, data)
        # Flush on device time, not wall time, so that the same input gives the same bytes.
        self._latest_usec[sensor] = timestamp_usec
        if timestamp_usec - self._flushed_usec.setdefault(sensor, timestamp_usec) \
                >= self.flush_interval_usec:
            self.writer.flush()
            self._flushed_usec = dict(self._latest_usec)

    def _log_ns(self, sensor: str, t_usec: int) -> int:
        """Device time -> log time: UTC from the session start when known, else device time."""
        if self.start_utc_ns is None:
            return t_usec * 1000
        anchor = self._anchor_usec.setdefault(sensor, t_usec)
        ns = self.start_utc_ns + (t_usec - anchor) * 1000
        if ns < 0:
            raise ValueError(f"sensor {sensor!r}: device time {t_usec} us is before 1970 on "
                             f"the session clock (start {self.start_time_utc})")
        return ns

    def _clock_metadata(self) -> dict[str, str]:
        if self.start_utc_ns is None:
            return {"log_time": "device", "payload_time": "device",
                    "note": "no session start time was given: log times are the sensors' "
                            "device time (since each device started), not a date"}
        meta = {"log_time": "utc", "payload_time": "device", "source": self.clock_source,
                "utc_at_device_time": utc_ns_text(self.start_utc_ns),
                "note": "log time of /<sensor>/* = utc_at_device_time + (device time - "
                        "device_time_usec.<sensor>); payloads (timestamp_usec, the RawImage "
                        "timestamp) stay device time"}
        for sensor, anchor in self._anchor_usec.items():
            meta[f"device_time_usec.{sensor}"] = str(anchor)
        return meta

    def _message(self, channel: int, log_time: int, data: bytes):
        seq = self._sequence.get(channel, 0)
        self._sequence[channel] = seq + 1
        self.writer.add_message(channel, log_time=log_time, data=data, publish_time=log_time,
                                sequence=seq)

    def _sensor(self, sensor: str) -> JointSet:
        try:
            return self._joint_sets[sensor]
        except KeyError:
            raise ValueError(f"sensor {sensor!r} was not added (call add_sensor first)") from None

    def write_bodies(self, sensor: str, frame: BodyFrame) -> None:
        js = self._sensor(sensor)
        if frame.positions_mm.shape[1:] != (js.n_joints, 3):
            raise ValueError(f"sensor {sensor!r} streams {js.name}; frame has "
                             f"{frame.positions_mm.shape[1:]} joints")
        self._add(sensor, "bodies", self._channels[(sensor, "bodies")], frame.timestamp_usec,
                  frame_line(frame))

    def write_depth(self, sensor: str, timestamp_usec: int, depth_u16: np.ndarray) -> None:
        self._sensor(sensor)
        depth = np.asarray(depth_u16)
        if depth.ndim != 2 or depth.dtype != np.uint16:
            raise ValueError(f"depth must be a (H, W) uint16 array, got {depth.dtype} "
                             f"{depth.shape}")
        h, w = depth.shape
        ts = int(timestamp_usec)
        msg = {
            "timestamp": {"sec": ts // 1_000_000, "nsec": (ts % 1_000_000) * 1000},
            "frame_id": f"{sensor}/depth_camera",
            "width": w, "height": h, "encoding": "16UC1", "step": 2 * w,
            "data": base64.b64encode(depth.astype("<u2", copy=False).tobytes()).decode("ascii"),
        }
        schema = self._schema(RAW_IMAGE_SCHEMA, RAW_IMAGE_JSONSCHEMA)
        channel = self._channel(sensor, "depth", schema)
        self._add(sensor, "depth", channel, ts, orjson.dumps(msg))

    def flush(self) -> None:
        """Write the chunk in progress (a crash after this loses nothing written so far)."""
        self.writer.flush()

    def close(self) -> None:
        if self._finished:
            return
        for sensor, calibration in list(self._pending_calibration.items()):
            # a sensor that sent nothing: at the session start (or device time 0)
            self._message(self._channels[(sensor, "calibration")],
                          self.start_utc_ns or 0, calibration)
        self._pending_calibration.clear()
        # at the end, when every sensor's first device time is known
        self.writer.add_metadata("kinfuse.clock", self._clock_metadata())
        self.writer.finish()
        self._finished = True
        self.out.commit()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:
            self.out.abandon()  # the .partial stays, readable up to its last chunk


# --- reading -------------------------------------------------------------------------------------

# What the mcap library raises on a damaged file (cut chunk, bad CRC, garbage record).
def _damage_errors() -> tuple[type[BaseException], ...]:
    from mcap.exceptions import McapError

    # MemoryError: a damaged length field makes the library allocate that many bytes;
    # OverflowError: one past 2^63, which it cannot even ask for (fuzz fused_mcap:195)
    errors: list[type[BaseException]] = [McapError, struct.error, ValueError, EOFError, OSError,
                                          MemoryError, OverflowError]
    try:
        import zstandard

        errors.append(zstandard.ZstdError)
    except ImportError:  # pragma: no cover - mcap depends on it
        pass
    return tuple(errors)


class McapFile:
    """An open MCAP file, read with the mcap library's public readers: its channels
    (`topics()`, `sensors()`), messages per topic (`messages()`) and metadata (`metadata()`),
    all of which survive damage: a file cut short or corrupted is read up to the damage (with
    a warning in `warnings`), as a recording interrupted by a crash leaves it. A context
    manager; the readers of capture and fused MCAP files are built on it."""

    def __init__(self, path):
        self.path = str(path)
        self.warnings: list[str] = []
        try:
            self.file = open(self.path, "rb")
        except FileNotFoundError:
            raise FormatError(self.path, None, "file not found") from None
        try:
            self._open()
        except BaseException:
            self.file.close()
            raise

    def _open(self):
        from mcap.reader import SeekingReader

        head = self.file.read(len(_MAGIC))
        if head != _MAGIC:
            raise FormatError(self.path, "byte 0", "not an MCAP file (bad magic)")
        self.file.seek(0, 2)
        self.size = self.file.tell()
        self.file.seek(self.size - len(_MAGIC))
        self.complete = self.size > 2 * len(_MAGIC) and self.file.read() == _MAGIC
        self.summary = None
        if self.complete:
            try:
                self.file.seek(0)
                self.reader = SeekingReader(self.file)
                self.summary = self.reader.get_summary()
            except _damage_errors():
                self.complete = False
        if self.summary is not None:
            self.channels = dict(self.summary.channels)
        else:
            self.channels = self._scan_channels()

    def _records(self) -> Iterator:
        """Every record up to the damage, streaming; sets `damage` to where and why it stopped."""
        from mcap.stream_reader import StreamReader

        self.file.seek(0)
        records = StreamReader(self.file, validate_crcs=True).records
        errors = _damage_errors()
        self.damage = f"byte {self.size}", "file ends without a footer"
        while True:
            try:
                record = next(records)
            except StopIteration:
                return
            except errors as e:
                self.damage = f"byte {self.file.tell()}", f"{type(e).__name__} {e}".strip()
                return
            yield record

    def _scan_channels(self) -> dict:
        from mcap.records import Channel

        return {r.id: r for r in self._records() if isinstance(r, Channel)}

    def topics(self) -> dict[str, object]:
        return {c.topic: c for c in self.channels.values()}

    def sensors(self, kinds=_KINDS) -> list[str]:
        seen: dict[str, None] = {}
        for channel in sorted(self.channels.values(), key=lambda c: c.id):
            split = _split_topic(channel.topic)
            if split and split[1] in kinds:
                seen[split[0]] = None
        return list(seen)

    def messages(self, topic: str) -> Iterator:
        """(channel, message) of one topic in file order, streaming."""
        if self.complete:
            try:
                for _, channel, message in self.reader.iter_messages(topics=[topic],
                                                                     log_time_order=False):
                    yield channel, message
                return
            except (*_damage_errors(), KeyError) as e:  # KeyError: a message of no channel
                raise FormatError(self.path, None, f"damaged MCAP ({type(e).__name__}: {e})") \
                    from None
        from mcap.records import Channel, Message

        wanted = None
        n = 0
        for record in self._records():
            if isinstance(record, Channel) and record.topic == topic:
                wanted = record
            elif isinstance(record, Message) and wanted is not None \
                    and record.channel_id == wanted.id:
                n += 1
                yield wanted, record
        where, why = self.damage
        self.warnings.append(f"{self.path}:{where}: cut short or damaged ({why}); read {n} "
                             f"{topic} messages before it, the rest is lost")

    def metadata(self, name: str) -> dict[str, str] | None:
        """The named metadata record's map (the first one), None if the file has none."""
        if self.complete:
            try:
                for record in self.reader.iter_metadata():
                    if record.name == name:
                        return dict(record.metadata)
                return None
            except _damage_errors():
                return None
        from mcap.records import Metadata

        for record in self._records():
            if isinstance(record, Metadata) and record.name == name:
                return dict(record.metadata)
        return None

    def close(self):
        self.file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def capture_clock(path, sensor: str | None = None) -> tuple[int, int, str] | None:
    """(UTC ns, device usec at that instant, source) of a capture MCAP's sensor (default: its
    first sensor with a clock), from its kinfuse.clock metadata; None when its log times are
    device time or it says nothing (older files, a capture cut short)."""
    with McapFile(path) as f:
        try:
            meta = f.metadata("kinfuse.clock") or {}
            anchors = {k.removeprefix("device_time_usec."): v for k, v in meta.items()
                       if k.startswith("device_time_usec.")}
            if meta.get("log_time") != "utc" or not anchors:
                return None
            device = anchors.get(sensor) if sensor else next(iter(anchors.values()))
            if device is None:
                return None  # that sensor is not in this capture
            return utc_text_ns(meta["utc_at_device_time"]), int(device), str(path)
        except (KeyError, ValueError):
            return None  # not a clock this version wrote: log times are not trusted either way


def mcap_sensors(path) -> list[str]:
    """The sensors of a capture MCAP that have a body stream, in the order they were added."""
    with McapFile(path) as f:
        return f.sensors(kinds=("bodies",))


class McapBodyReader(BodyStream):
    """One sensor's body stream from a capture MCAP; a context manager.

    `sensor` may be omitted when the file holds exactly one body stream.
    """

    def __init__(self, path, sensor: str | None = None):
        super().__init__()
        self.path = str(path)
        self._file = McapFile(self.path)
        try:
            sensors = self._file.sensors(kinds=("bodies",))
            if sensor is None:
                if len(sensors) != 1:
                    raise FormatError(self.path, None, (
                        f"holds {len(sensors)} body streams ({', '.join(sensors)}); pick one "
                        "with a sensor id") if sensors else "holds no /<sensor>/bodies topic")
                sensor = sensors[0]
            elif sensor not in sensors:
                raise FormatError(self.path, None, f"no body stream for sensor {sensor!r} "
                                  f"(it has: {', '.join(sensors) or 'none'})")
            self.topic = _topic(sensor, "bodies")
            meta = dict(self._file.topics()[self.topic].metadata)
            try:
                offset = int(meta.get("time_offset_usec", 0))
            except ValueError:
                raise FormatError(self.path, self.topic, "time_offset_usec metadata must be an "
                                  "integer") from None
            as_timestamp(offset, self.path, self.topic, "time_offset_usec metadata")
            self.info = StreamInfo(
                path=self.path, format="mcap", sensor=sensor,
                joint_set=joint_set(meta.get("joint_set", "k4abt32"), self.path, self.topic),
                frame=meta.get("frame", "depth_camera"), time_offset_usec=offset,
            )
        except BaseException:
            self._file.close()
            raise

    def close(self):
        self._file.close()

    def __iter__(self) -> Iterator[BodyFrame]:
        J = self.info.joint_set.n_joints
        loads = orjson.loads
        fast = BodyLineParser(J).parse  # the JSONL fast path; None: the checked general path
        for n, (channel, message) in enumerate(self._file.messages(self.topic)):
            where = f"{self.topic} message {n} (log time {message.log_time} ns)"
            if channel.message_encoding != "json":
                raise FormatError(self.path, where, f"expected json messages, channel encoding "
                                  f"is {channel.message_encoding!r}")
            frame = fast(bytes(message.data), n)
            if frame is None:
                try:
                    rec = loads(message.data)
                except orjson.JSONDecodeError as e:
                    raise FormatError(self.path, where, f"not valid JSON ({e})") from None
                frame = frame_from_record(self, rec, where, n, J)
            self.frames_read += 1
            yield frame
        self.warnings.extend(self._file.warnings)
        self._file.warnings.clear()
        self.finish_warnings()


class McapCaptureReader:
    """Everything in a capture MCAP, per sensor; a context manager. Streams depth frames."""

    def __init__(self, path):
        self.path = str(path)
        self._file = McapFile(self.path)

    @property
    def warnings(self) -> list[str]:
        return self._file.warnings

    @property
    def sensors(self) -> list[str]:
        """Every sensor with any of bodies, calibration or depth, in the order they were added."""
        return self._file.sensors()

    def has_depth(self, sensor: str) -> bool:
        return _topic(sensor, "depth") in self._file.topics()

    def calibration_json(self, sensor: str) -> bytes | None:
        """The sensor's factory calibration.json as written, or None if the capture has none."""
        topic = _topic(sensor, "calibration")
        if topic not in self._file.topics():
            return None
        for _, message in self._file.messages(topic):
            return bytes(message.data)
        return None

    def body_stream(self, sensor: str | None = None) -> McapBodyReader:
        return McapBodyReader(self.path, sensor)

    def depth_frames(self, sensor: str) -> Iterator[tuple[int, np.ndarray]]:
        """(device timestamp_usec, (H, W) uint16 depth in mm) per depth message, streaming."""
        topic = _topic(sensor, "depth")
        if topic not in self._file.topics():
            return
        for n, (_, message) in enumerate(self._file.messages(topic)):
            where = f"{topic} message {n} (log time {message.log_time} ns)"
            try:
                msg = orjson.loads(message.data)
                w, h, step = int(msg["width"]), int(msg["height"]), int(msg["step"])
                encoding = msg["encoding"]
                stamp = msg["timestamp"]
                ts = int(stamp["sec"]) * 1_000_000 + int(stamp["nsec"]) // 1000
                raw = base64.b64decode(msg["data"], validate=True)
            except (orjson.JSONDecodeError, KeyError, TypeError, ValueError) as e:
                raise FormatError(self.path, where, f"expected a foxglove.RawImage ({e})") from None
            if encoding not in ("16UC1", "mono16"):
                raise FormatError(self.path, where, f"expected 16UC1 depth, got {encoding!r}")
            if step < 2 * w or len(raw) != step * h:
                raise FormatError(self.path, where, f"{len(raw)} bytes do not make {h} rows of "
                                  f"{step} bytes for width {w}")
            rows = np.frombuffer(raw, np.uint8).reshape(h, step)[:, : 2 * w]
            yield ts, np.array(rows).view("<u2").astype(np.uint16, copy=False)  # writable copy

    def close(self):
        self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
