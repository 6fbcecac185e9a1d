"""Body stream JSONL (`*.bodies.jsonl`): a header line, then one body-tracking frame per line.

Header: {"kinfuse": "bodies", "version": 1, "sensor": "<id>", "joint_set": "k4abt32",
"units": "mm", "frame": "depth_camera"} (optional "time_offset_usec"). Frame lines use the field
names of Microsoft's offline_processor: {"timestamp_usec", "frame_id", "bodies": [{"body_id",
"joint_positions", "joint_orientations", "joint_confidences"}]}; orientations and confidences are
optional (identity and MEDIUM). NaN joints are written as null and read back as dropped joints.
"""

from __future__ import annotations

import os
import select
import stat
import sys
import time
from collections.abc import Callable, Iterator

import orjson

from kinfuse.errors import FormatError
from kinfuse.io.base import AtomicOutput, BodyStream, StreamInfo, frame_from_bodies, frame_to_record
from kinfuse.io.body_lines import BodyLineParser
from kinfuse.io.output import PARTIAL
from kinfuse.io.values import as_timestamp
from kinfuse.skeleton import K4ABT32, BodyFrame, JointSet, joint_set

VERSION = 1
_BUFFER_BYTES = 1 << 20  # big reads: line iteration is ~3x faster than with the 8 KiB default
# A frame line is ~2 KB per body in kinfuse's layout (~4 KB with 17-digit floats); 1 MiB is
# hundreds of bodies, beyond any tracker's frame. Longer is not a body stream (`- < /dev/zero`
# grew until MemoryError): refused with its line number before it is held in memory.
MAX_LINE_BYTES = 1 << 20
# How long --follow waits for a stream's next data (or for the file, or a FIFO's writer, to
# appear) before it ends the stream with a warning: a recorder starting its sensors or pausing
# between takes is silent for seconds (the old fixed 2 s cut real recordings short).
FOLLOW_TIMEOUT_S = 10.0


def _parse_header(path: str, line: bytes) -> dict:
    try:
        header = orjson.loads(line)
    except orjson.JSONDecodeError as e:
        raise FormatError(path, "line 1", f"header is not JSON ({e})") from None
    if not isinstance(header, dict) or header.get("kinfuse") != "bodies":
        raise FormatError(path, "line 1", 'expected a header {"kinfuse": "bodies", ...}')
    if header.get("version") != VERSION:
        raise FormatError(
            path, "line 1", f"unsupported body stream version {header.get('version')!r} "
            f"(this kinfuse reads version {VERSION})"
        )
    if header.get("units", "mm") != "mm":
        raise FormatError(path, "line 1", f"units must be mm, got {header.get('units')!r}")
    types = (("sensor", str), ("frame", str), ("joint_set", str), ("time_offset_usec", int))
    for key, kind in types:
        if key in header and not isinstance(header[key], kind):
            raise FormatError(path, "line 1", f"header {key} must be a {kind.__name__}, "
                              f"got {header[key]!r}")
    if "time_offset_usec" in header:  # as --time-offset: beyond any clock (10^16 us: 317 years)
        as_timestamp(header["time_offset_usec"], path, "line 1", "header time_offset_usec")
    return header


def read_header(path) -> StreamInfo:
    """Read only the header of a body stream file."""
    path = str(path)
    try:
        with open(path, "rb") as f:
            line = f.readline(MAX_LINE_BYTES + 1)
    except FileNotFoundError:
        raise FormatError(path, None, "file not found") from None
    _check_length(path, line, 1)
    return _info_from_header(path, _parse_header(path, line))


def _check_length(path: str, line: bytes, lineno: int) -> None:
    if len(line) > MAX_LINE_BYTES:
        raise FormatError(path, f"line {lineno}", f"longer than {MAX_LINE_BYTES} bytes: not a "
                          "body stream line")


def parse_header_line(source: str, line: bytes) -> tuple[dict, StreamInfo]:
    """A header line from anywhere (a file's line 1, a network message named `source`): the
    header and its StreamInfo, or a FormatError naming the source."""
    header = _parse_header(source, line)
    return header, _info_from_header(source, header)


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
    """Stream frames from a body stream JSONL file (or stdin for "-"); a context manager.

    A cut last line (no newline, not JSON) is counted in `lines_lost` with a warning; a bad
    line before the end is a FormatError naming the line; a line longer than MAX_LINE_BYTES is
    one too. A FIFO is opened without blocking: no writer within `follow_timeout_s` is a
    FormatError (`open` alone would wait forever).

    With `follow`, the reader waits for a file that is still being written: for the file
    itself to appear, for its header, and for each next line, each for up to
    `follow_timeout_s` (inf: as long as it takes); giving up ends the stream with a warning.
    `kinfuse record` writes `<name>.partial` until the session ends and then renames it:
    following `<name>` reads `<name>.partial` while it exists, and the stream ends at once when
    the rename shows the recording finished. `stop()` (polled while waiting) ends it early.
    """

    def __init__(self, path, follow: bool = False, follow_timeout_s: float = FOLLOW_TIMEOUT_S,
                 poll_s: float = 0.05, stop: Callable[[], bool] | None = None):
        super().__init__()
        self.path = str(path)
        self.follow = follow
        self.follow_timeout_s = follow_timeout_s
        self.poll_s = poll_s
        self.stop = stop or (lambda: False)
        self.lines_lost = 0
        # the recorder's `<name>.partial` being read, and the name it gets when complete
        self.partial, self.final = (self.path, self.path[:-len(PARTIAL)]) \
            if self.path.endswith(PARTIAL) else (None, None)
        if self.path == "-":
            self.file = sys.stdin.buffer
        else:
            self.file = self._open()
        try:
            first = next(self._follow_lines(), b"") if follow else \
                self.file.readline(MAX_LINE_BYTES + 1)
            _check_length(self.path, first, 1)
            if follow and not first and self.stop():
                raise KeyboardInterrupt
            if follow and not first:
                raise FormatError(self.path, "line 1", f"no header within {self._waited()} "
                                  "(--follow-timeout)")
            if not first.strip():
                raise FormatError(self.path, "line 1", "empty file, expected a body stream header")
            self.header = _parse_header(self.path, first)
            self.info = _info_from_header(self.path, self.header)
        except BaseException:
            self.close()
            raise

    def _open(self):
        path = self.path
        if self.follow:
            path = self._wait_for_file()
        try:
            if stat.S_ISFIFO(os.stat(path).st_mode):
                return self._open_fifo(path)
            return open(path, "rb", buffering=_BUFFER_BYTES)
        except FileNotFoundError:
            raise FormatError(self.path, None, "file not found") from None
        except IsADirectoryError:
            raise FormatError(self.path, None, "is a directory, expected a file") from None
        except PermissionError:
            raise FormatError(self.path, None, "cannot be read (permission denied)") from None

    def _wait_for_file(self) -> str:
        """The name to read: the file, or the recorder's `.partial` of it; waits for either."""
        partial = self.path + PARTIAL
        deadline = time.monotonic() + self.follow_timeout_s
        while True:
            if os.path.exists(self.path):
                return self.path
            if os.path.exists(partial):
                self.partial, self.final = partial, self.path
                return partial
            if self.stop():
                raise KeyboardInterrupt  # the signal stop() reports ends the wait
            if time.monotonic() > deadline:
                raise FormatError(self.path, None, f"file not found (waited {self._waited()} "
                                  f"for it or {os.path.basename(partial)} to appear)")
            time.sleep(self.poll_s)

    def _waited(self) -> str:
        return f"{self.follow_timeout_s:g} s"

    def _open_fifo(self, path: str):
        """Open a FIFO without blocking, and wait (bounded) for its writer's first bytes."""
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
        try:
            poller = select.poll()
            poller.register(fd, select.POLLIN)
            deadline = time.monotonic() + self.follow_timeout_s
            while not poller.poll(min(0.2, max(0.0, deadline - time.monotonic())) * 1000):
                if self.stop():
                    raise KeyboardInterrupt
                if time.monotonic() >= deadline:
                    raise FormatError(self.path, None, f"a FIFO no writer wrote to within "
                                      f"{self._waited()} (--follow-timeout)")
            os.set_blocking(fd, True)
            return os.fdopen(fd, "rb", buffering=_BUFFER_BYTES)
        except BaseException:
            os.close(fd)
            raise

    def close(self):
        if self.file is not sys.stdin.buffer:
            self.file.close()

    def _writer_done(self) -> bool:
        """The recorder renamed the `.partial` being read to its final name: nothing follows."""
        if self.partial is None or os.path.exists(self.partial):
            return False
        try:
            return os.path.samestat(os.stat(self.final), os.fstat(self.file.fileno()))
        except OSError:
            return False

    def _follow_lines(self) -> Iterator[bytes]:
        """Complete lines of a file that is still being written; a last partial line at the
        end (no newline when the wait ends) is yielded as is."""
        readline = self.file.readline
        pending = b""
        idle_since = None
        while True:
            line = readline(MAX_LINE_BYTES + 1)
            if not line:
                idle_since = idle_since or time.monotonic()
                if self._writer_done() or self.stop():
                    if pending:
                        yield pending
                    return
                if time.monotonic() - idle_since > self.follow_timeout_s:
                    self.warnings.append(
                        f"{self.path}: no new data for {self._waited()} (--follow-timeout): "
                        f"stopped following it after {self.frames_read} frames")
                    if pending:
                        yield pending
                    return
                time.sleep(self.poll_s)
                continue
            idle_since = None
            if pending:
                line, pending = pending + line, b""
            if not line.endswith(b"\n") and len(line) <= MAX_LINE_BYTES:
                pending = line  # the writer has not finished this line yet
                continue
            yield line

    def _lines(self) -> Iterator[bytes]:
        readline = self.file.readline
        while line := readline(MAX_LINE_BYTES + 1):
            yield line

    def __iter__(self) -> Iterator[BodyFrame]:
        J = self.info.joint_set.n_joints
        path = self.path
        loads = orjson.loads
        fast = BodyLineParser(J).parse  # any layout; None: the general path
        lineno = 1
        for line in self._follow_lines() if self.follow else self._lines():
            lineno += 1
            if len(line) > MAX_LINE_BYTES:
                _check_length(path, line, lineno)
            frame = fast(line, lineno - 2)
            if frame is not None:
                self.frames_read += 1
                yield frame
                continue
            try:
                rec = loads(line)
            except orjson.JSONDecodeError as e:
                if not line.strip():
                    continue
                if not line.endswith(b"\n"):  # only the last line can lack one: a cut write
                    self.lines_lost += 1
                    self.warnings.append(
                        f"{path}:line {lineno}: cut last line ignored (1 frame lost)")
                    break
                raise FormatError(path, f"line {lineno}", f"not valid JSON ({e})") from None
            self.frames_read += 1
            yield frame_from_record(self, rec, f"line {lineno}", lineno - 2, J)
        self.finish_warnings()


def frame_from_record(stream: BodyStream, rec, where: str, default_frame_id: int,
                      n_joints: int) -> BodyFrame:
    """One parsed body-stream frame record (a JSONL line, an MCAP bodies message) as a frame."""
    try:
        ts = rec["timestamp_usec"]
        bodies = rec["bodies"]
        fid = rec.get("frame_id", default_frame_id)
    except (KeyError, TypeError, AttributeError):
        raise FormatError(stream.info.path, where,
                          "expected a frame with timestamp_usec and bodies") from None
    if type(ts) is not int or type(fid) is not int:  # not booleans, not floats
        raise FormatError(stream.info.path, where, "timestamp_usec and frame_id must be "
                          f"integers, got {ts!r}, {fid!r}")
    if not isinstance(bodies, list):
        raise FormatError(stream.info.path, where, "bodies must be a list")
    if bodies:
        return frame_from_bodies(stream, bodies, ts, fid, where)
    return BodyFrame.empty(n_joints, ts, fid)


def header_record(sensor: str, joint_set_: JointSet = K4ABT32, frame: str = "depth_camera",
                  time_offset_usec: int | None = None, **extra) -> dict:
    header = {"kinfuse": "bodies", "version": VERSION, "sensor": sensor,
              "joint_set": joint_set_.name, "units": "mm", "frame": frame}
    if time_offset_usec is not None:
        header["time_offset_usec"] = int(time_offset_usec)
    header.update(extra)
    return header


def frame_line(frame: BodyFrame) -> bytes:
    """One frame as its JSONL line, without the newline (also the MCAP bodies payload): orjson
    of frame_to_record (numpy arrays serialised natively, after rounding; NaN as null)."""
    return orjson.dumps(frame_to_record(frame), option=orjson.OPT_SERIALIZE_NUMPY)


class BodiesJsonlWriter:
    """Write a body stream JSONL atomically (see AtomicOutput), flushing after every frame so
    that a crash loses at most the frame being written."""

    def __init__(self, path, sensor: str, joint_set_: JointSet = K4ABT32,
                 frame: str = "depth_camera", time_offset_usec: int | None = None, **extra):
        self.joint_set = joint_set_
        self.out = AtomicOutput(path, keep_partial=True)  # a recording keeps every frame
        self.file = self.out.file
        self.frames_written = 0
        self.file.write(orjson.dumps(header_record(sensor, joint_set_, frame, time_offset_usec,
                                                   **extra)) + b"\n")

    def write(self, frame: BodyFrame):
        if frame.positions_mm.shape[1:] != (self.joint_set.n_joints, 3):
            raise ValueError(f"frame has {frame.positions_mm.shape[1:]} joints, this stream is "
                             f"{self.joint_set.name} ({self.joint_set.n_joints} joints)")
        self.file.write(frame_line(frame) + b"\n")
        self.file.flush()
        self.frames_written += 1

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.out.__exit__(*exc)

    def close(self):
        self.out.commit()
