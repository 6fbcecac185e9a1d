"""Fused people: JSONL (write + read) and a Foxglove-viewable MCAP (write; its /fused/bodies read).

JSONL: line 1 `{"kinfuse": "fused", "version": 1, "joint_set", "units": "mm", "frame": "world",
"sensors": [...]}` (plus "matcher"), then one line per frame: `{"timestamp_usec": int (master
clock), "bodies": [{"id": int, "joint_positions": [[x, y, z] x J] (world mm),
"joint_orientations": [[w, x, y, z] x J], "joint_confidences": [0..3 x J], "sources":
[{"sensor": str, "body_id": int, "relabelled": true (only when so)}], "isolated": bool,
"relabelled": bool}]}`.

MCAP: /fused/bodies (json, the same frame objects), /fused/scene (foxglove.SceneUpdate: a sphere
per joint and a line list of bones per person, metres, one colour per id; with --surfaces the
surfaces' outlines, once, and each pointing ray with its hit), /world/sensors
(foxglove.FrameTransforms, the sensor poses) and, optionally, /inputs/<sensor>/bodies and
/inputs/<sensor>/scene: each sensor's own bodies in the world frame, for comparison.

MCAP clock: log times (and the Foxglove messages' timestamps) are UTC when the session's
wall-clock start is known (`find_wall_clock`: a capture MCAP's own kinfuse.clock, session.json's
start_time_utc beside the streams, else the DateUTC of the sensor's MKV), as the session start
plus device time since the first frame; the kinfuse payloads keep device time
(`timestamp_usec`). Without any of them, log time is device time. The metadata record "kinfuse.clock" says which, and from where. Profile "kinfuse"
(custom: json messages, jsonschema schemas, Foxglove's for the 3D topics).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import orjson

from kinfuse.errors import FormatError, UsageError
from kinfuse.geometry import matrix_to_quat
from kinfuse.io.base import read_bounded
from kinfuse.io.output import Output
from kinfuse.io.values import (
    ORIENTATION_LIMIT,
    WORLD_POSITION_LIMIT_MM,
    as_array,
    as_dict,
    as_int,
    as_list,
    as_timestamp,
    check_limit,
)
from kinfuse.skeleton import BodyFrame, Confidence, JointSet, joint_set

VERSION = 1
_MAX_LINE = 64 << 20  # a fused frame of 100 people is ~1 MB; longer is not a fused file
_NUMPY = orjson.OPT_SERIALIZE_NUMPY
MCAP_PROFILE = "kinfuse"


@dataclass(frozen=True)
class WallClock:
    """UTC of one device instant: log time = utc_ns + (device time - device_usec) * 1000."""

    utc_ns: int
    device_usec: int
    source: str  # the file it comes from
    # what timestamp_usec in the payloads is: "device" (a file fuse: the reference sensor's
    # device time) or "utc" (a live fuse: the fuser's wall clock, UTC microseconds; device_usec
    # per frame then names each sensor's device timestamp)
    payload_time: str = "device"

    def log_ns(self, t_usec: int) -> int:
        return self.utc_ns + (int(t_usec) - self.device_usec) * 1000


def _utc_ns(text: str) -> int:
    from datetime import datetime, timezone

    t = datetime.fromisoformat(text.strip().replace("Z", "+00:00"))
    if t.tzinfo is None:
        t = t.replace(tzinfo=timezone.utc)
    return int(round(t.timestamp() * 1e6)) * 1000


def _session_clock(directory: Path, sensor: str | None) -> WallClock | None:
    path = directory / "session.json"
    try:
        doc = orjson.loads(read_bounded(path))
        utc = _utc_ns(doc["start_time_utc"])
    except (OSError, ValueError, TypeError, KeyError, AttributeError, orjson.JSONDecodeError,
            FormatError):
        return None  # no session, or not one that says when it started
    starts = {s.get("id"): s.get("first_timestamp_usec", s.get("start_offset_usec"))
              for s in doc.get("sensors", []) if isinstance(s, dict)}
    starts = {k: int(v) for k, v in starts.items() if isinstance(v, (int, float))}
    if not starts:
        return None
    # the session started when its first frame was taken: that sensor's first device time
    device = starts.get(sensor, min(starts.values()))
    return WallClock(utc, device, str(path))


def _mkv_clock(path: Path) -> WallClock | None:
    """k4arecorder writes the Matroska DateUTC (FFmpeg's creation_time): when the recording
    started, i.e. at the device time of its first block (K4A_START_OFFSET_NS)."""
    if not path.is_file():
        return None
    import av

    try:
        with av.open(str(path)) as c:
            md = dict(c.metadata)
        return WallClock(_utc_ns(md["creation_time"]), int(md.get("K4A_START_OFFSET_NS", 0)) // 1000,
                         str(path))
    except (OSError, ValueError, KeyError, av.error.FFmpegError):
        return None


def find_wall_clock(stream_paths, sensor: str | None = None) -> WallClock | None:
    """When the session of these body streams started, in UTC, and at which device time of
    `sensor` (the one whose clock the fused output keeps): from session.json beside a stream,
    else from the sensor's MKV beside it (<sensor>.mkv, or the stream's own stem). None when
    neither says (bare body streams, stdin). A capture MCAP says itself (its kinfuse.clock)."""
    from kinfuse.io.mcap import capture_clock

    for p in dict.fromkeys(str(p) for p in stream_paths if str(p).lower().endswith(".mcap")):
        found = capture_clock(p, sensor)
        if found is not None:
            return WallClock(*found)
    dirs = [Path(p).parent for p in stream_paths if str(p) != "-"]
    for d in dict.fromkeys(dirs):
        clock = _session_clock(d, sensor)
        if clock is not None:
            return clock
    for p in (Path(p) for p in stream_paths if str(p) != "-"):
        stem = p.name.split(".", 1)[0]
        for name in dict.fromkeys([f"{sensor}.mkv" if sensor else None, f"{stem}.mkv"]):
            clock = _mkv_clock(p.parent / name) if name else None
            if clock is not None:
                return clock
    return None


@dataclass
class FusedFrame:
    """One output instant: P people as arrays, plus their sources and flags."""

    timestamp_usec: int
    ids: np.ndarray  # (P,)
    positions_mm: np.ndarray  # (P, J, 3) world
    quat_wxyz: np.ndarray  # (P, J, 4) world
    confidence: np.ndarray  # (P, J) uint8
    sources: list[list[tuple[str, int, bool]]]  # per person: (sensor, body_id, relabelled)
    isolated: np.ndarray  # (P,) bool
    relabelled: np.ndarray  # (P,) bool
    # a live output's instants are on the fuser's clock: per sensor fused into the instant,
    # the device timestamp of its frame (what maps the instant back to device time); None in
    # a file fuse, whose timestamp_usec is device time already
    device_usec: dict[str, int] | None = None
    # per person, fields added to its body object (kinfuse.surfaces: pointing, looking...);
    # None for the plain output
    extra: list[dict] | None = None

    @property
    def n_people(self) -> int:
        return len(self.ids)


def header_record(joint_set_: JointSet, sensors: list[str], **extra) -> dict:
    header = {"kinfuse": "fused", "version": VERSION, "joint_set": joint_set_.name,
              "units": "mm", "frame": "world", "sensors": list(sensors)}
    header.update(extra)
    return header


def _rounded(x: np.ndarray, scale: float) -> np.ndarray:
    """np.round(x, decimals) for scale = 10**decimals, as a new C-contiguous array (what orjson
    serialises): numpy's own steps (multiply, rint, divide; the same numbers), without
    np.round's Python-level dispatch, a measurable share of writing a frame."""
    y = np.multiply(x, scale, order="C")
    np.rint(y, out=y)
    return np.divide(y, scale, out=y)


def frame_record(frame: FusedFrame) -> dict:
    """A FusedFrame as its JSON-ready object (numpy arrays serialised by orjson)."""
    pos = _rounded(frame.positions_mm, 10.0)  # 0.1 mm
    quat = _rounded(frame.quat_wxyz, 1e5)
    conf = frame.confidence  # orjson writes integer arrays of any width alike
    if conf.dtype.kind not in "iu" or not conf.flags.c_contiguous:
        conf = conf.astype(np.int64)
    rec = {"timestamp_usec": int(frame.timestamp_usec), "bodies": [
        {"id": pid, "joint_positions": p, "joint_orientations": q, "joint_confidences": c,
         "sources": [{"sensor": s, "body_id": b, "relabelled": True} if r
                     else {"sensor": s, "body_id": b} for s, b, r in sources],
         "isolated": isolated, "relabelled": relabelled}
        for pid, p, q, c, sources, isolated, relabelled in zip(
            frame.ids.tolist(), pos, quat, conf, frame.sources, frame.isolated.tolist(),
            frame.relabelled.tolist(), strict=True)]}
    if frame.device_usec is not None:
        rec["device_usec"] = frame.device_usec
    if frame.extra is not None:
        for body, extra in zip(rec["bodies"], frame.extra, strict=True):
            body.update(extra)
    return rec


def frame_line(frame: FusedFrame) -> bytes:
    """One frame as its JSONL line, newline included: orjson of frame_record (numpy arrays
    serialised natively after rounding; NaN as null)."""
    return orjson.dumps(frame_record(frame), option=_NUMPY | orjson.OPT_APPEND_NEWLINE)


class FusedJsonlWriter:
    """Fused JSONL to a file (atomically, see kinfuse.io.output) or "-" for stdout. Written
    straight to a stream (stdout, a FIFO), every frame is flushed so that a consumer (jq, a
    follower) sees it as it is fused; a file only appears under its name when complete, so its
    frames are buffered."""

    def __init__(self, path, joint_set_: JointSet, sensors: list[str], **header_extra):
        self.out = Output(path)
        self.file = self.out.file
        self.frames_written = 0
        self._flush_each = self.out.direct
        self.file.write(orjson.dumps(header_record(joint_set_, sensors, **header_extra)) + b"\n")

    def write(self, frame: FusedFrame, inputs=None) -> None:
        self.file.write(frame_line(frame))
        if self._flush_each:
            self.file.flush()
        self.frames_written += 1

    def flush(self) -> None:
        """Every frame so far out of the buffer (a live run does this after each frame)."""
        self.file.flush()

    def commit(self):
        self.out.commit()

    def abandon(self):
        self.out.abandon()


# --- reading ---------------------------------------------------------------------------------


@dataclass
class FusedInfo:
    path: str
    joint_set: JointSet
    sensors: list[str]
    header: dict = field(default_factory=dict)


def _frame_from_record(rec, J: int, path: str, where: str) -> FusedFrame:
    """A fused frame object, checked strictly (numbers are numbers, shapes as the joint set)."""
    rec = as_dict(rec, path, where, "a fused frame")
    if "timestamp_usec" not in rec or "bodies" not in rec:
        raise FormatError(path, where, "a fused frame needs timestamp_usec and bodies")
    ts = as_timestamp(rec["timestamp_usec"], path, where)
    bodies = as_list(rec["bodies"], path, where, "bodies")
    P = len(bodies)
    ids, pos, quat, conf, sources, isolated, relabelled = [], [], [], [], [], [], []
    for k, b in enumerate(bodies):
        at = f"{where} body {k}"
        b = as_dict(b, path, at, "a fused body")
        for key in ("id", "joint_positions", "joint_orientations", "joint_confidences", "sources"):
            if key not in b:
                raise FormatError(path, at, f"a fused body needs {key}")
        ids.append(as_int(b["id"], path, at, "id"))
        pos.append(as_array(b["joint_positions"], (J, 3), path, at, "joint_positions"))
        check_limit(pos[-1], WORLD_POSITION_LIMIT_MM, path, at, "joint_positions", " mm")
        quat.append(as_array(b["joint_orientations"], (J, 4), path, at, "joint_orientations"))
        check_limit(quat[-1], ORIENTATION_LIMIT, path, at, "joint_orientations")
        c = as_array(b["joint_confidences"], (J,), path, at, "joint_confidences", np.int64)
        if c.size and (c.min() < 0 or c.max() > 3):
            raise FormatError(path, at, "joint_confidences must be levels 0..3")
        conf.append(c.astype(np.uint8))
        person = []
        for src in as_list(b["sources"], path, at, "sources"):
            src = as_dict(src, path, at, "a source")
            if not isinstance(src.get("sensor"), str):
                raise FormatError(path, at, "a source needs a sensor id (a string)")
            person.append((src["sensor"], as_int(src.get("body_id"), path, at, "body_id"),
                           src.get("relabelled", False) is True))
        sources.append(person)
        isolated.append(b.get("isolated", False) is True)
        relabelled.append(b.get("relabelled", False) is True)
    device = None
    if "device_usec" in rec:  # live outputs only (older files and file fuses have none)
        raw = as_dict(rec["device_usec"], path, where, "device_usec")
        device = {}
        for sensor, d in raw.items():
            device[sensor] = as_timestamp(d, path, where, f"device_usec of {sensor}")
    return FusedFrame(ts, np.array(ids, np.int64), np.array(pos).reshape(P, J, 3),
                      np.array(quat).reshape(P, J, 4), np.array(conf, np.uint8).reshape(P, J),
                      sources, np.array(isolated, bool), np.array(relabelled, bool), device)


def _check_header(path: str, header, where: str) -> FusedInfo:
    if not isinstance(header, dict) or header.get("kinfuse") != "fused":
        raise FormatError(path, where, 'expected a header {"kinfuse": "fused", ...}')
    if header.get("version") != VERSION:
        raise FormatError(path, where, f"unsupported fused version {header.get('version')!r}")
    js = joint_set(header.get("joint_set", "k4abt32"), path, where)
    sensors = header.get("sensors", [])
    if not isinstance(sensors, list) or not all(isinstance(s, str) for s in sensors):
        raise FormatError(path, where, "sensors must be a list of sensor ids")
    return FusedInfo(path, js, list(sensors), header)


class FusedReader:
    """Stream FusedFrames from a fused JSONL file or the /fused/bodies topic of a fused MCAP.

    A cut last JSONL line is skipped and noted in `warnings`."""

    def __init__(self, path):
        self.path = str(path)
        self.warnings: list[str] = []
        self.mcap = Path(self.path).suffix.lower() == ".mcap"
        try:
            self.file = open(self.path, "rb")
        except FileNotFoundError:
            raise FormatError(self.path, None, "file not found") from None
        except IsADirectoryError:
            raise FormatError(self.path, None, "is a directory, expected a file") from None
        try:
            if self.mcap:
                self.info = self._mcap_header()
            else:
                line = self.file.readline(_MAX_LINE)
                try:
                    header = orjson.loads(line)
                except orjson.JSONDecodeError:
                    raise FormatError(self.path, "line 1", "header is not JSON") from None
                self.info = _check_header(self.path, header, "line 1")
        except BaseException:
            self.file.close()
            raise

    def _mcap_header(self) -> FusedInfo:
        from kinfuse.io.mcap import McapFile

        with McapFile(self.path) as mcap:  # a cut or damaged file is read up to the damage
            channel = mcap.topics().get("/fused/bodies")
        meta = dict(channel.metadata) if channel is not None else {}
        if "header" not in meta:
            raise FormatError(self.path, "/fused/bodies", "no fused bodies channel with a header")
        self.file.seek(0)
        try:
            header = orjson.loads(meta["header"])
        except orjson.JSONDecodeError:
            raise FormatError(self.path, "/fused/bodies", "header metadata is not JSON") from None
        return _check_header(self.path, header, "/fused/bodies")

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.file.close()

    def __iter__(self):
        J = self.info.joint_set.n_joints
        if self.mcap:
            from kinfuse.io.mcap import McapFile

            with McapFile(self.path) as mcap:
                for n, (_, msg) in enumerate(mcap.messages("/fused/bodies")):
                    where = f"/fused/bodies message {n}"
                    try:
                        rec = orjson.loads(msg.data)
                    except orjson.JSONDecodeError:
                        raise FormatError(self.path, where, "not valid JSON") from None
                    yield _frame_from_record(rec, J, self.path, where)
                self.warnings.extend(mcap.warnings)
            return
        lineno = 1
        while True:
            line = self.file.readline(_MAX_LINE)
            lineno += 1
            if not line:
                return
            if len(line) >= _MAX_LINE and not line.endswith(b"\n"):
                raise FormatError(self.path, f"line {lineno}", f"longer than {_MAX_LINE} bytes")
            if not line.strip():
                continue
            try:
                rec = orjson.loads(line)
            except orjson.JSONDecodeError:
                if not line.endswith(b"\n"):
                    self.warnings.append(f"{self.path}:line {lineno}: cut last line ignored")
                    return
                raise FormatError(self.path, f"line {lineno}", "not valid JSON") from None
            yield _frame_from_record(rec, J, self.path, f"line {lineno}")


# --- MCAP ------------------------------------------------------------------------------------

_PALETTE = np.array([
    (0.90, 0.10, 0.10), (0.10, 0.45, 0.90), (0.10, 0.70, 0.20), (0.95, 0.60, 0.05),
    (0.60, 0.20, 0.80), (0.05, 0.75, 0.75), (0.90, 0.30, 0.60), (0.55, 0.40, 0.15),
    (0.40, 0.40, 0.40), (0.70, 0.80, 0.10),
])


def _obj(properties: dict, title: str | None = None, required=None) -> dict:
    """A JSON schema object; every property required unless told (as Foxglove's schemas do)."""
    o = {"type": "object", "properties": properties,
         "required": list(properties) if required is None else required}
    if title:
        o["title"] = title
    return o


def _arr(items: dict) -> dict:
    return {"type": "array", "items": items}


_NUM, _INT, _STR, _BOOL = ({"type": "number"}, {"type": "integer"}, {"type": "string"},
                           {"type": "boolean"})
_VEC = _obj({k: _NUM for k in "xyz"}, "foxglove.Vector3")
_QUAT = _obj({k: _NUM for k in "xyzw"}, "foxglove.Quaternion")
_COLOR = _obj({k: _NUM for k in "rgba"}, "foxglove.Color")
_TIME = _obj({"sec": _INT, "nsec": _INT}, "time")
_POSE = _obj({"position": _VEC, "orientation": _QUAT}, "foxglove.Pose")
_ENTITY = _obj({
    "timestamp": _TIME, "frame_id": _STR, "id": _STR, "lifetime": _TIME, "frame_locked": _BOOL,
    "metadata": _arr(_obj({"key": _STR, "value": _STR})),
    "arrows": _arr({"type": "object"}), "cubes": _arr({"type": "object"}),
    "spheres": _arr(_obj({"pose": _POSE, "size": _VEC, "color": _COLOR},
                         "foxglove.SpherePrimitive")),
    "cylinders": _arr({"type": "object"}),
    "lines": _arr(_obj({"type": _INT, "pose": _POSE, "thickness": _NUM, "scale_invariant": _BOOL,
                        "points": _arr(_VEC), "color": _COLOR, "colors": _arr(_COLOR),
                        "indices": _arr(_INT)}, "foxglove.LinePrimitive")),
    "triangles": _arr({"type": "object"}),
    "texts": _arr(_obj({"pose": _POSE, "billboard": _BOOL, "font_size": _NUM,
                        "scale_invariant": _BOOL, "color": _COLOR, "text": _STR},
                       "foxglove.TextPrimitive")),
    "models": _arr({"type": "object"}),
}, "foxglove.SceneEntity")
SCENE_UPDATE_SCHEMA = _obj({"deletions": _arr(_obj({"timestamp": _TIME, "type": _INT, "id": _STR})),
                            "entities": _arr(_ENTITY)}, "foxglove.SceneUpdate")
FRAME_TRANSFORMS_SCHEMA = _obj({"transforms": _arr(_obj({
    "timestamp": _TIME, "parent_frame_id": _STR, "child_frame_id": _STR, "translation": _VEC,
    "rotation": _QUAT}, "foxglove.FrameTransform"))}, "foxglove.FrameTransforms")
_SOURCE = _obj({"sensor": _STR, "body_id": _INT, "relabelled": _BOOL}, required=["sensor", "body_id"])
FUSED_FRAME_SCHEMA = _obj({"timestamp_usec": _INT, "bodies": _arr(_obj({
    "id": _INT, "joint_positions": _arr(_arr(_NUM)), "joint_orientations": _arr(_arr(_NUM)),
    "joint_confidences": _arr(_INT), "sources": _arr(_SOURCE), "isolated": _BOOL,
    "relabelled": _BOOL})), "device_usec": {"type": "object", "additionalProperties": _INT}},
    "kinfuse.FusedFrame", required=["timestamp_usec", "bodies"])
WORLD_BODIES_SCHEMA = _obj({"timestamp_usec": _INT, "frame_id": _INT, "bodies": _arr(_obj({
    "body_id": _INT, "joint_positions": _arr(_arr(_NUM)), "joint_orientations": _arr(_arr(_NUM)),
    "joint_confidences": _arr(_INT)}))}, "kinfuse.BodyFrame")
_IDENTITY_POSE = {"position": {"x": 0.0, "y": 0.0, "z": 0.0},
                  "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def _clock_metadata(clock: WallClock | None) -> dict[str, str]:
    if clock is None:
        return {"log_time": "device", "payload_time": "device",
                "note": "no session.json or MKV start time beside the inputs: log times are the "
                        "sensors' device time (since the device started), not a date"}
    from datetime import datetime, timezone

    if clock.payload_time == "utc":
        return {"log_time": "utc", "payload_time": "utc", "source": clock.source,
                "note": "log time = timestamp_usec in /fused/bodies: the fuser's wall clock "
                        "(UTC microseconds) at each instant; device_usec in each frame holds "
                        "the device timestamp of every sensor's frame fused into it"}
    utc = datetime.fromtimestamp(clock.utc_ns / 1e9, tz=timezone.utc)
    return {"log_time": "utc", "payload_time": "device", "source": clock.source,
            "utc_at_device_time": utc.isoformat(timespec="microseconds").replace("+00:00", "Z"),
            "device_time_usec": str(clock.device_usec),
            "note": "log time = utc_at_device_time + (device time - device_time_usec); "
                    "timestamp_usec in /fused/bodies and /inputs/*/bodies stays device time"}


def _time(usec: int) -> dict:
    return {"sec": int(usec // 1_000_000), "nsec": int(usec % 1_000_000) * 1000}


def _color(rgb, a: float = 1.0) -> dict:
    return {"r": float(rgb[0]), "g": float(rgb[1]), "b": float(rgb[2]), "a": a}


def scene_entities(t_usec: int, prefix: str, ids, positions_mm: np.ndarray,
                   confidence: np.ndarray, joint_set_: JointSet, colors, joint_size_m=0.05,
                   thickness_m=0.015, alpha=1.0, labels=True) -> list[dict]:
    """foxglove.SceneEntity dicts: one per skeleton, joints as spheres, bones as a line list."""
    pos_m = np.round(positions_mm / 1000.0, 4)
    bones = joint_set_.bones
    ts = _time(t_usec)
    life = {"sec": 0, "nsec": 200_000_000}  # a person nobody sees any more fades out
    names = joint_set_.joint_names
    head = names.index("HEAD") if "HEAD" in names else names.index("Head") if "Head" in names else 0
    entities = []
    for i, pid in enumerate(ids):
        seen = confidence[i] > Confidence.NONE
        pts = pos_m[i].tolist()
        xyz = [{"x": p[0], "y": p[1], "z": p[2]} for p in pts]
        color = _color(colors[i], alpha)
        size = {"x": joint_size_m, "y": joint_size_m, "z": joint_size_m}
        spheres = [{"pose": {"position": xyz[j], "orientation": _IDENTITY_POSE["orientation"]},
                    "size": size, "color": color} for j in np.nonzero(seen)[0].tolist()]
        ok = seen[bones].all(1)
        points = [xyz[j] for j in bones[ok].ravel().tolist()]
        entity = {"timestamp": ts, "frame_id": "world", "id": f"{prefix}{pid}", "lifetime": life,
                  "frame_locked": False, "metadata": [], "arrows": [], "cubes": [],
                  "spheres": spheres, "cylinders": [],
                  "lines": [{"type": 2, "pose": _IDENTITY_POSE, "thickness": thickness_m,
                             "scale_invariant": False, "points": points, "color": color,
                             "colors": [], "indices": []}],
                  "triangles": [], "texts": [], "models": []}
        if labels:
            top = dict(xyz[head])
            top["z"] = top["z"] + 0.25
            entity["texts"] = [{"pose": {"position": top, "orientation": _IDENTITY_POSE["orientation"]},
                                "billboard": True, "font_size": 14.0, "scale_invariant": True,
                                "color": color, "text": f"{pid}"}]
        entities.append(entity)
    return entities


def _entity(t_usec: int, eid: str, life: dict, lines=(), spheres=()) -> dict:
    return {"timestamp": _time(t_usec), "frame_id": "world", "id": eid, "lifetime": life,
            "frame_locked": False, "metadata": [], "arrows": [], "cubes": [],
            "spheres": list(spheres), "cylinders": [], "lines": list(lines), "triangles": [],
            "texts": [], "models": []}


def _line(points_mm, color, thickness_m=0.01) -> dict:
    pts = [{"x": p[0] / 1000.0, "y": p[1] / 1000.0, "z": p[2] / 1000.0} for p in points_mm]
    return {"type": 0, "pose": _IDENTITY_POSE, "thickness": thickness_m,
            "scale_invariant": False, "points": pts, "color": color, "colors": [],
            "indices": []}


def surface_entities(t_usec: int, surfaces: dict) -> list[dict]:
    """The surfaces of a fused header ({ID: {"corners": [TL, TR, BR, BL] mm}}) as outlines
    that stay (lifetime 0)."""
    white = _color((0.9, 0.9, 0.9))
    forever = {"sec": 0, "nsec": 0}
    return [_entity(t_usec, f"surface/{sid}", forever, [_line(
        [*s["corners"], s["corners"][0]], white, 0.02)]) for sid, s in surfaces.items()]


def pointing_entities(frame: FusedFrame, t_usec: int, surfaces: dict | None = None
                      ) -> list[dict]:
    """Per person pointing (kinfuse.surfaces fields in frame.extra): the ray from its origin to
    its hit on a surface of `surfaces` (a fused header's), drawn as a sphere, or 2 m long."""
    if not frame.extra:
        return []
    out = []
    life = {"sec": 0, "nsec": 200_000_000}
    for pid, extra in zip(frame.ids.tolist(), frame.extra, strict=True):
        p = extra.get("pointing")
        if not p:
            continue
        color = _color(_PALETTE[pid % len(_PALETTE)])
        o = np.array(p["ray"]["origin"], float)
        end = o + 2000.0 * np.array(p["ray"]["direction"], float)
        spheres = []
        s = (surfaces or {}).get(p.get("surface"))
        if s is not None and p.get("mm") is not None:
            tl, tr, _, bl = (np.array(c, float) for c in s["corners"])
            u, v = tr - tl, bl - tl
            end = tl + u / np.linalg.norm(u) * p["mm"][0] + v / np.linalg.norm(v) * p["mm"][1]
            spheres = [{"pose": {"position": {"x": end[0] / 1000, "y": end[1] / 1000,
                                              "z": end[2] / 1000},
                                 "orientation": _IDENTITY_POSE["orientation"]},
                        "size": {"x": 0.06, "y": 0.06, "z": 0.06}, "color": color}]
        out.append(_entity(t_usec, f"pointing/{pid}", life, [_line([o, end], color, 0.008)],
                           spheres))
    return out


def fused_scene(frame: FusedFrame, joint_set_: JointSet, t_usec: int,
                surfaces: dict | None = None, outline: bool = True) -> dict:
    """The fused people of a frame as a foxglove.SceneUpdate dict stamped t_usec (one colour per
    id): what the MCAP's /fused/scene and `fuse --foxglove` both show; with --surfaces, the
    pointing rays and hits, and `surfaces` (a fused header's) as outlines."""
    colors = _PALETTE[frame.ids % len(_PALETTE)]
    entities = scene_entities(t_usec, "person/", frame.ids.tolist(), frame.positions_mm,
                              frame.confidence, joint_set_, colors)
    entities += pointing_entities(frame, t_usec, surfaces)
    if surfaces and outline:
        entities += surface_entities(t_usec, surfaces)
    return {"deletions": [], "entities": entities}


def frame_transforms(poses: dict[str, np.ndarray], sensors, t_usec: int) -> dict:
    """A foxglove.FrameTransforms dict: world -> each sensor (poses: sensor_to_world, mm)."""
    tfs = []
    for s in sensors:
        T = poses[s]
        w, x, y, z = matrix_to_quat(T[:3, :3]).tolist()
        tx, ty, tz = (T[:3, 3] / 1000.0).tolist()
        tfs.append({"timestamp": _time(t_usec), "parent_frame_id": "world", "child_frame_id": s,
                    "translation": {"x": tx, "y": ty, "z": tz},
                    "rotation": {"x": x, "y": y, "z": z, "w": w}})
    return {"transforms": tfs}


_MCAP_END_USEC = 2**64 // 1000


class FusedMcapWriter:
    """A fused MCAP, written atomically; `write(frame, inputs)` takes the fused frame and,
    with `with_inputs`, {sensor: BodyFrame in world} of the same instant."""

    def __init__(self, path, joint_set_: JointSet, sensors: list[str],
                 poses: dict[str, np.ndarray], with_inputs: bool = False,
                 clock: WallClock | None = None, **header_extra):
        """poses: sensor_to_world per sensor; clock: the session's wall-clock start (log times
        in UTC), None for device time; header_extra goes into the header (it may hold its own
        "sensor_to_world", as the pipeline's does)."""
        from mcap.writer import Writer

        if str(path) == "-":
            raise FormatError(path, None, "MCAP cannot go to stdout; give an .mcap file name")
        self.out = Output(path)
        self.js = joint_set_
        self.sensors = list(sensors)
        self.poses = poses
        self.with_inputs = with_inputs
        self.frames_written = 0
        self.clock = clock
        self.writer = Writer(self.out.file)
        self.writer.start(profile=MCAP_PROFILE, library="kinfuse")
        self.writer.add_metadata("kinfuse.clock", _clock_metadata(clock))
        header = orjson.dumps(header_record(joint_set_, sensors, **header_extra)).decode()

        schema_ids = {}

        def channel(topic, schema, **meta):
            name = schema["title"]
            if name not in schema_ids:
                schema_ids[name] = self.writer.register_schema(
                    name=name, encoding="jsonschema", data=orjson.dumps(schema))
            sid = schema_ids[name]
            return self.writer.register_channel(topic=topic, message_encoding="json",
                                                schema_id=sid, metadata=meta)

        self.ch_bodies = channel("/fused/bodies", FUSED_FRAME_SCHEMA, header=header)
        self.ch_scene = channel("/fused/scene", SCENE_UPDATE_SCHEMA)
        self.ch_tf = channel("/world/sensors", FRAME_TRANSFORMS_SCHEMA)
        self.ch_inputs = {}
        if with_inputs:
            for s in self.sensors:
                self.ch_inputs[s] = (
                    channel(f"/inputs/{s}/bodies", WORLD_BODIES_SCHEMA, sensor=s, frame="world"),
                    channel(f"/inputs/{s}/scene", SCENE_UPDATE_SCHEMA),
                )
        self._tf_written = False
        self.surfaces = header_extra.get("surfaces")  # kinfuse.surfaces: drawn in the scene
        self._surfaces_drawn = False

    def _stamp_usec(self, t_usec: int) -> int:
        """Device time -> the time the Foxglove messages carry (UTC when the clock is known)."""
        return self.clock.log_ns(t_usec) // 1000 if self.clock else int(t_usec)

    def _add(self, channel: int, t_usec: int, obj) -> None:
        """One message at device time t_usec: obj is a JSON-ready object or its JSON text."""
        ns = self.clock.log_ns(t_usec) if self.clock else int(t_usec) * 1000
        data = obj if isinstance(obj, bytes) else orjson.dumps(obj, option=_NUMPY)
        self.writer.add_message(channel, log_time=ns, publish_time=ns, data=data)

    def write(self, frame: FusedFrame, inputs: dict[str, BodyFrame] | None = None) -> None:
        t = frame.timestamp_usec
        if not 0 <= self._stamp_usec(t) < _MCAP_END_USEC:  # MCAP log times are unsigned 64-bit ns
            raise UsageError(f"{self.out.path}: master time {t} us cannot be an MCAP log time "
                             "(0 to 2^64 ns); shift the sensors' clocks with --time-offset")
        if not self._tf_written:
            self._add(self.ch_tf, t, frame_transforms(self.poses, self.sensors,
                                                      self._stamp_usec(t)))
            self._tf_written = True
        self._add(self.ch_bodies, t, frame_line(frame)[:-1])  # the JSONL line's object
        outline = not self._surfaces_drawn  # the surfaces' outlines stay: drawn once
        self._surfaces_drawn = True
        self._add(self.ch_scene, t, fused_scene(frame, self.js, self._stamp_usec(t),
                                                self.surfaces, outline))
        if self.with_inputs and inputs:
            for k, s in enumerate(self.sensors):
                f = inputs.get(s)
                if f is None:
                    continue
                ch_b, ch_s = self.ch_inputs[s]
                rec = {"timestamp_usec": int(t), "frame_id": int(f.frame_id), "bodies": [
                    {"body_id": int(b), "joint_positions": np.round(f.positions_mm[i], 1),
                     "joint_orientations": np.round(f.quat_wxyz[i], 5),
                     "joint_confidences": f.confidence[i].astype(np.int64)}
                    for i, b in enumerate(f.ids.tolist())]}
                self._add(ch_b, t, rec)
                grey = np.tile(0.5 + 0.4 * _PALETTE[k % len(_PALETTE)] * 0.5, (f.n_bodies, 1))
                self._add(ch_s, t, {"deletions": [], "entities": scene_entities(
                    self._stamp_usec(t), f"{s}/", f.ids.tolist(), f.positions_mm, f.confidence, self.js, grey,
                    joint_size_m=0.03, thickness_m=0.008, alpha=0.6, labels=False)})
        self.frames_written += 1

    def flush(self) -> None:
        """Everything written so far out as complete chunks, the file flushed (a live run after
        each frame: a reader of a FIFO or of the growing file sees the frame at once; each frame
        is then a chunk of its own, compressed alone)."""
        self.writer.flush()

    def commit(self):
        self.writer.finish()
        self.out.commit()

    def abandon(self):
        self.out.abandon()
