"""Body stream JSONL (`*.bodies.jsonl`): a header line, then one body-tracking frame per line."""

from __future__ import annotations

import sys
import time

import orjson

from kinfuse.errors import FormatError
from kinfuse.io.base import AtomicOutput, BodyStream, StreamInfo, frame_from_bodies, frame_to_record
from kinfuse.skeleton import K4ABT32, BodyFrame, JointSet, joint_set

VERSION = 1


def _parse_header(path: str, line: bytes) -> dict:
    try:
        header = orjson.loads(line)
    except orjson.JSONDecodeError as e:
        raise FormatError(path, "line 1", f"header is not JSON ({e})") from None
    if not isinstance(header, dict) or header.get("kinfuse") != "bodies":
        raise FormatError(path, "line 1", 'expected a header {"kinfuse": "bodies", ...}')
    if header.get("version") != VERSION:
        raise FormatError(path, "line 1", f"unsupported body stream version {header.get('version')!r}")
    if header.get("units", "mm") != "mm":
        raise FormatError(path, "line 1", f"units must be mm, got {header.get('units')!r}")
    return header


def read_header(path) -> StreamInfo:
    """Read only the header of a body stream file."""
    with open(path, "rb") as f:
        return _info_from_header(str(path), _parse_header(str(path), f.readline()))


def _info_from_header(path: str, header: dict) -> StreamInfo:
    return StreamInfo(
        path=path,
        format="bodies_jsonl",
        sensor=str(header.get("sensor") or _stem(path)),
        joint_set=joint_set(header.get("joint_set", "k4abt32"), path, "line 1"),
        frame=header.get("frame", "depth_camera"),
        time_offset_usec=int(header.get("time_offset_usec", 0)),
    )


def _stem(path: str) -> str:
    name = path.rsplit("/", 1)[-1]
    return name.split(".", 1)[0] if name != "-" else "stdin"


class BodiesJsonlReader(BodyStream):
    """Stream frames from a body stream JSONL file (or stdin for "-").

    A cut last line (no newline, not JSON) is counted as lost with a warning; a bad line before
    the end is a FormatError naming the line. With `follow`, waits for a growing file until
    `idle_timeout_s` passes without new data.
    """

    def __init__(self, path, follow: bool = False, idle_timeout_s: float = 2.0, poll_s: float = 0.05):
        super().__init__()
        self.path = str(path)
        self.follow = follow
        self.idle_timeout_s = idle_timeout_s
        self.poll_s = poll_s
        self.file = sys.stdin.buffer if self.path == "-" else open(self.path, "rb")
        first = self.file.readline()
        if not first:
            raise FormatError(self.path, "line 1", "empty file, expected a body stream header")
        self.header = _parse_header(self.path, first)
        self.info = _info_from_header(self.path, self.header)
        self.lines_lost = 0

    def close(self):
        if self.file is not sys.stdin.buffer:
            self.file.close()

    def _lines(self):
        readline = self.file.readline
        pending = b""
        idle_since = None
        while True:
            line = readline()
            if not line:
                if not self.follow:
                    if pending:
                        yield pending, False
                    return
                idle_since = idle_since or time.monotonic()
                if time.monotonic() - idle_since > self.idle_timeout_s:
                    if pending:
                        yield pending, False
                    return
                time.sleep(self.poll_s)
                continue
            idle_since = None
            if pending:
                line, pending = pending + line, b""
            if not line.endswith(b"\n"):
                if self.follow:
                    pending = line  # the writer has not finished this line yet
                    continue
                yield line, False
                return
            yield line, True

    def __iter__(self):
        J = self.info.joint_set.n_joints
        lineno = 1
        for line, complete in self._lines():
            lineno += 1
            if not line.strip():
                continue
            try:
                rec = orjson.loads(line)
            except orjson.JSONDecodeError as e:
                if not complete:
                    self.lines_lost += 1
                    self.warnings.append(
                        f"{self.path}:line {lineno}: cut last line ignored (1 frame lost)"
                    )
                    break
                raise FormatError(self.path, f"line {lineno}", f"not valid JSON ({e})") from None
            where = f"line {lineno}"
            try:
                ts, fid, bodies = rec["timestamp_usec"], rec.get("frame_id", lineno - 2), rec["bodies"]
            except (KeyError, TypeError):
                raise FormatError(self.path, where, "a frame needs timestamp_usec and bodies") from None
            if not isinstance(ts, int):
                raise FormatError(self.path, where, f"timestamp_usec must be an integer, got {ts!r}")
            self.frames_read += 1
            yield frame_from_bodies(self, bodies, ts, fid, where) if bodies else BodyFrame.empty(J, ts, fid)
        self.finish_warnings()


def header_record(sensor: str, joint_set_: JointSet = K4ABT32, frame: str = "depth_camera",
                  time_offset_usec: int | None = None, **extra) -> dict:
    header = {"kinfuse": "bodies", "version": VERSION, "sensor": sensor,
              "joint_set": joint_set_.name, "units": "mm", "frame": frame}
    if time_offset_usec is not None:
        header["time_offset_usec"] = int(time_offset_usec)
    header.update(extra)
    return header


class BodiesJsonlWriter:
    """Write a body stream JSONL atomically (see AtomicOutput), flushing after every frame."""

    def __init__(self, path, sensor: str, joint_set_: JointSet = K4ABT32,
                 frame: str = "depth_camera", time_offset_usec: int | None = None, **extra):
        self.out = AtomicOutput(path)
        self.file = self.out.file
        self.frames_written = 0
        self._write(header_record(sensor, joint_set_, frame, time_offset_usec, **extra))

    def _write(self, obj):
        self.file.write(orjson.dumps(obj, option=orjson.OPT_SERIALIZE_NUMPY))
        self.file.write(b"\n")

    def write(self, frame: BodyFrame):
        self._write(frame_to_record(frame))
        self.file.flush()
        self.frames_written += 1

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.out.__exit__(*exc)

    def close(self):
        self.out.commit()
