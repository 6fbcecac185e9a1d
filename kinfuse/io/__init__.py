"""Readers and writers, one module per format. `open_stream` picks the body-stream reader."""

from __future__ import annotations

import os
import re
from pathlib import Path

from kinfuse.errors import FormatError
from kinfuse.io.base import BodyStream, StreamInfo

BODY_STREAM_KINDS = ("bodies_jsonl", "k4abt_json", "ntu", "mcap")
_KINFUSE_KIND = re.compile(rb'"kinfuse"\s*:\s*"(\w+)"')
_KINDS = {"bodies": "bodies_jsonl", "fused": "fused_jsonl", "extrinsics": "extrinsics", "truth": "truth",
          "session": "session"}


def detect_kind(path) -> str:
    """The format of a file, by suffix and then content: one of bodies_jsonl, k4abt_json, ntu,
    mcap, mkv, extrinsics, fused_jsonl, truth."""
    p = str(path)
    if p == "-":
        return "bodies_jsonl"
    if not Path(p).exists():
        raise FormatError(p, None, "file not found")
    if not os.access(p, os.R_OK):
        raise FormatError(p, None, "cannot be read (permission denied)")
    suffix = Path(p).suffix.lower()
    if suffix == ".mkv":
        return "mkv"
    if suffix == ".mcap":
        return "mcap"
    if suffix == ".skeleton":
        return "ntu"
    if not Path(p).is_file() and not Path(p).is_dir():  # a FIFO or device: it cannot be read
        return "bodies_jsonl"  # twice, so it is what a pipe carries, as stdin ("-") is
    try:
        with open(p, "rb") as f:
            head = f.read(4096)
    except FileNotFoundError:
        raise FormatError(p, None, "file not found") from None
    except IsADirectoryError:
        raise FormatError(p, None, "is a directory, expected a file") from None
    except PermissionError:
        raise FormatError(p, None, "cannot be read (permission denied)") from None
    if head.startswith(b"\xef\xbb\xbf"):
        raise FormatError(p, "byte 0", "starts with a UTF-8 byte order mark; save it as UTF-8 "
                          "without one")
    if head.startswith(b"\x89MCAP"):
        return "mcap"
    if head.startswith(b"\x1a\x45\xdf\xa3"):
        return "mkv"
    match = _KINFUSE_KIND.search(head[:512]) if head.lstrip().startswith(b"{") else None
    if match and match.group(1).decode() in _KINDS:
        return _KINDS[match.group(1).decode()]
    if b"k4abt_sdk_version" in head or b'"frames"' in head:
        return "k4abt_json"
    if suffix in (".jsonl", ".json"):
        raise FormatError(p, "line 1", "not a kinfuse file or offline_processor JSON")
    raise FormatError(p, None, "unknown file type (expected .bodies.jsonl, .json, .skeleton, .mkv or .mcap)")


def followed_as_jsonl(path) -> bool:
    """With --follow, whether `path` is read as a body stream JSONL that may still be growing
    (or not exist yet: the recorder writes `<name>.partial` first) without looking inside: its
    content may not be there yet."""
    p = str(path)
    return p == "-" or p.lower().endswith((".jsonl", ".partial")) or not os.path.exists(p)


def open_stream(path, sensor: str | None = None, **options) -> BodyStream:
    """Open one sensor's body stream from any supported format; use as a context manager.

    `sensor` picks a sensor inside a multi-sensor MCAP, or names the sensor of a format that
    has none (offline_processor JSON, NTU). `options` go to the body stream JSONL reader
    (follow, follow_timeout_s, stop: kinfuse.io.bodies_jsonl.BodiesJsonlReader).
    """
    if options.get("follow") and followed_as_jsonl(path):
        from kinfuse.io.bodies_jsonl import BodiesJsonlReader

        return BodiesJsonlReader(path, **options)
    kind = detect_kind(path)
    if kind == "bodies_jsonl":
        from kinfuse.io.bodies_jsonl import BodiesJsonlReader

        return BodiesJsonlReader(path, **options)
    if kind == "k4abt_json":
        from kinfuse.io.k4abt_json import K4abtJsonReader

        return K4abtJsonReader(path, sensor=sensor)
    if kind == "ntu":
        from kinfuse.io.ntu import NtuReader

        return NtuReader(path, sensor=sensor)
    if kind == "mcap":
        from kinfuse.io.mcap import McapBodyReader

        return McapBodyReader(path, sensor=sensor)
    raise FormatError(path, None, f"is a {kind} file, not a body stream")


def stream_sensors(path) -> list[str]:
    """The sensors whose body streams a file holds (several for a capture MCAP)."""
    kind = detect_kind(path)
    if kind == "mcap":
        from kinfuse.io.mcap import mcap_sensors

        return mcap_sensors(path)
    with open_stream(path) as s:
        return [s.info.sensor]


__all__ = ["BodyStream", "StreamInfo", "detect_kind", "followed_as_jsonl", "open_stream",
           "stream_sensors"]
