"""Payloads of the live rig: exactly the body-stream JSONL lines, so one format, one parser.

A header message is the body-stream header line (kinfuse.io.bodies_jsonl) plus "host" (the
publishing machine), "publisher" (its Zenoh session id) and "publisher_start_utc"; a bodies
message is one frame line without its newline, read by the same BodyLineParser fast path and
strict general path as a file's lines. A message's attachment, when present, is
{"publisher": id, "sent_usec": wall-clock microseconds when put}: who sent it (two processes
publishing one sensor are told apart) and when (latency). Other programs may leave it out.
"""

from __future__ import annotations

from dataclasses import replace

import orjson

from kinfuse.errors import FormatError
from kinfuse.io.base import BodyStream, StreamInfo
from kinfuse.io.bodies_jsonl import frame_from_record, frame_line, parse_header_line
from kinfuse.io.body_lines import BodyLineParser
from kinfuse.skeleton import BodyFrame

__all__ = ["FrameDecoder", "attachment", "frame_payload", "header_payload", "parse_attachment",
           "parse_header"]


def header_payload(header: dict, host: str, publisher: str, started_utc: str) -> bytes:
    return orjson.dumps({**header, "host": host, "publisher": publisher,
                         "publisher_start_utc": started_utc})


def parse_header(key: str, payload: bytes) -> tuple[dict, StreamInfo]:
    """A header message: (header, StreamInfo), FormatError naming the key when it is not one."""
    return parse_header_line(str(key), bytes(payload))


frame_payload = frame_line  # one body-stream frame line, no newline


def attachment(publisher: str, sent_usec: int) -> bytes:
    return orjson.dumps({"publisher": publisher, "sent_usec": int(sent_usec)})


def parse_attachment(raw: bytes | None) -> tuple[str | None, int | None]:
    """(publisher, sent_usec) of an attachment; (None, None) for none or one not of ours."""
    if not raw:
        return None, None
    try:
        doc = orjson.loads(raw)
        publisher, sent = doc.get("publisher"), doc.get("sent_usec")
    except (orjson.JSONDecodeError, AttributeError):
        return None, None
    return (publisher if isinstance(publisher, str) else None,
            sent if type(sent) is int else None)


class _WireStream(BodyStream):
    """What the general frame path needs of a stream: the source's name and joint set."""

    def __init__(self, info: StreamInfo):
        super().__init__()
        self.info = info


class FrameDecoder:
    """Frame messages of one sensor (joint set from its header) -> BodyFrames; FormatError
    naming the key and message number for anything that is not a valid frame line."""

    def __init__(self, info: StreamInfo, key: str):
        self.key = key
        self.n_joints = info.joint_set.n_joints
        self._fast = BodyLineParser(self.n_joints).parse
        self._stream = _WireStream(replace(info, path=key))
        self.count = 0

    def decode(self, payload: bytes) -> BodyFrame:
        self.count += 1
        frame = self._fast(payload, self.count - 1)
        if frame is not None:
            return frame
        where = f"message {self.count}"
        try:
            rec = orjson.loads(payload)
        except orjson.JSONDecodeError as e:
            raise FormatError(self.key, where, f"not valid JSON ({e})") from None
        return frame_from_record(self._stream, rec, where, self.count - 1, self.n_joints)

    @property
    def dropped_joints(self) -> int:
        return self._stream.dropped_joints
