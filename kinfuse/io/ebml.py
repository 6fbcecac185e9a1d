"""Minimal EBML (the binary format under Matroska): element ids, variable-size integers, and a
streaming element walker over a file. Enough to write the Azure Kinect MKV layout and to check a
recording's structure; decoding frames is left to FFmpeg (PyAV)."""

from __future__ import annotations

import struct
from collections.abc import Iterator
from typing import BinaryIO

# Element ids (with their length-marker bits, as Matroska's spec writes them).
EBML = 0x1A45DFA3
EBML_VERSION, EBML_READ_VERSION = 0x4286, 0x42F7
EBML_MAX_ID_LENGTH, EBML_MAX_SIZE_LENGTH = 0x42F2, 0x42F3
DOC_TYPE, DOC_TYPE_VERSION, DOC_TYPE_READ_VERSION = 0x4282, 0x4287, 0x4285
VOID = 0xEC
SEGMENT, CHAPTERS = 0x18538067, 0x1043A770
SEEK_HEAD, SEEK, SEEK_ID, SEEK_POSITION = 0x114D9B74, 0x4DBB, 0x53AB, 0x53AC
INFO = 0x1549A966
TIMECODE_SCALE, DURATION, MUXING_APP, WRITING_APP = 0x2AD7B1, 0x4489, 0x4D80, 0x5741
TITLE = 0x7BA9
TRACKS, TRACK_ENTRY = 0x1654AE6B, 0xAE
TRACK_NUMBER, TRACK_UID, TRACK_TYPE, CODEC_ID, CODEC_PRIVATE = 0xD7, 0x73C5, 0x83, 0x86, 0x63A2
TRACK_NAME, DEFAULT_DURATION = 0x536E, 0x23E383
VIDEO, PIXEL_WIDTH, PIXEL_HEIGHT = 0xE0, 0xB0, 0xBA
CLUSTER, TIMECODE, SIMPLE_BLOCK, BLOCK_GROUP, BLOCK = 0x1F43B675, 0xE7, 0xA3, 0xA0, 0xA1
BLOCK_DURATION = 0x9B
CUES, CUE_POINT, CUE_TIME, CUE_TRACK_POSITIONS = 0x1C53BB6B, 0xBB, 0xB3, 0xB7
CUE_TRACK, CUE_CLUSTER_POSITION = 0xF7, 0xF1
ATTACHMENTS, ATTACHED_FILE = 0x1941A469, 0x61A7
FILE_NAME, FILE_MIME_TYPE, FILE_DATA, FILE_UID = 0x466E, 0x4660, 0x465C, 0x46AE
TAGS, TAG, TARGETS, TARGET_TYPE = 0x1254C367, 0x7373, 0x63C0, 0x63CA
TAG_TRACK_UID, TAG_ATTACHMENT_UID = 0x63C5, 0x63C6
SIMPLE_TAG, TAG_NAME, TAG_STRING = 0x67C8, 0x45A3, 0x4487

# Children of a Segment: they also end an unknown-size Cluster.
TOP_LEVEL_IDS = frozenset({SEEK_HEAD, INFO, TRACKS, CLUSTER, CUES, ATTACHMENTS, TAGS, CHAPTERS})
UNKNOWN_SIZE = -1  # the all-ones size marker: "until the parent (or the file) ends"

TRACK_TYPE_VIDEO, TRACK_TYPE_SUBTITLE = 1, 0x11


# -- writing -------------------------------------------------------------------------------------

def encode_id(element_id: int) -> bytes:
    return element_id.to_bytes((element_id.bit_length() + 7) // 8, "big")


def encode_size(n: int, length: int | None = None) -> bytes:
    """A size as an EBML vint; `length` forces a width (to patch it in place later)."""
    if length is None:
        length = 1
        while n >= (1 << (7 * length)) - 1:
            length += 1
    if n >= (1 << (7 * length)) - 1:
        raise ValueError(f"size {n} does not fit a {length}-byte vint")
    return (n | (1 << (7 * length))).to_bytes(length, "big")


def unknown_size(length: int = 8) -> bytes:
    """The reserved all-ones size of `length` bytes (its marker bit included)."""
    return ((1 << (7 * length + 1)) - 1).to_bytes(length, "big")


def element(element_id: int, payload: bytes) -> bytes:
    return encode_id(element_id) + encode_size(len(payload)) + payload


def uint(element_id: int, value: int) -> bytes:
    return element(element_id, value.to_bytes(max(1, (value.bit_length() + 7) // 8), "big"))


def double(element_id: int, value: float) -> bytes:
    return element(element_id, struct.pack(">d", value))


def text(element_id: int, value: str) -> bytes:
    return element(element_id, value.encode("utf-8"))


def master(element_id: int, *children: bytes) -> bytes:
    return element(element_id, b"".join(children))


def void(total_len: int) -> bytes:
    """A Void element of exactly `total_len` bytes (>= 2), to reserve space for a later patch."""
    if total_len < 2:
        raise ValueError("a Void element needs at least 2 bytes")
    if total_len - 2 < 127:
        return bytes([VOID]) + encode_size(total_len - 2, 1) + b"\x00" * (total_len - 2)
    return bytes([VOID]) + encode_size(total_len - 9, 8) + b"\x00" * (total_len - 9)


# -- reading -------------------------------------------------------------------------------------

class EbmlError(ValueError):
    """Malformed or cut EBML at a byte offset."""

    def __init__(self, offset: int, message: str):
        self.offset = offset
        super().__init__(f"byte {offset}: {message}")


def _read_vint(f: BinaryIO, offset: int, keep_marker: bool) -> tuple[int, int]:
    first = f.read(1)
    if not first:
        raise EbmlError(offset, "end of file inside an element header")
    b0 = first[0]
    if b0 == 0:
        raise EbmlError(offset, "invalid variable-size integer (leading zero byte)")
    length = 9 - b0.bit_length()
    rest = f.read(length - 1)
    if len(rest) != length - 1:
        raise EbmlError(offset, "end of file inside an element header")
    raw = int.from_bytes(first + rest, "big")
    if keep_marker:
        return raw, length
    value = raw & ((1 << (7 * length)) - 1)
    if value == (1 << (7 * length)) - 1:
        value = UNKNOWN_SIZE
    return value, length


def read_header(f: BinaryIO, offset: int) -> tuple[int, int, int]:
    """Read an element header at `offset` (the file is positioned there): (id, size, header
    length). size is UNKNOWN_SIZE for an unknown-size element."""
    element_id, id_len = _read_vint(f, offset, keep_marker=True)
    if id_len > 4:
        raise EbmlError(offset, "element id longer than 4 bytes")
    size, size_len = _read_vint(f, offset + id_len, keep_marker=False)
    return element_id, size, id_len + size_len


def iter_elements(f: BinaryIO, start: int, end: int | None,
                  parent_ids: frozenset = frozenset()) -> Iterator[tuple[int, int, int, int]]:
    """Yield (id, offset, header_len, size) of the children in [start, end) without reading
    payloads. `end` None means the end of the file. An unknown-size child ends at the next
    element whose id is a sibling (one of `parent_ids`' level, i.e. not a master child id); the
    caller handles it by descending with iter_elements(f, offset + header_len, None)."""
    pos = start
    while end is None or pos < end:
        f.seek(pos)
        probe = f.read(1)
        if not probe:
            return
        f.seek(pos)
        element_id, size, header_len = read_header(f, pos)
        yield element_id, pos, header_len, size
        if size == UNKNOWN_SIZE:
            return  # the caller descends into it; its siblings cannot be found without parsing
        pos += header_len + size


def read_payload(f: BinaryIO, offset: int, size: int) -> bytes:
    f.seek(offset)
    data = f.read(size)
    if len(data) != size:
        raise EbmlError(offset, f"end of file inside a {size}-byte element")
    return data


def decode_uint(data: bytes) -> int:
    return int.from_bytes(data, "big") if data else 0


def decode_float(data: bytes) -> float:
    if len(data) == 4:
        return struct.unpack(">f", data)[0]
    if len(data) == 8:
        return struct.unpack(">d", data)[0]
    return 0.0


def decode_block_header(data: bytes) -> tuple[int, int, int, int]:
    """(track number, relative timecode, flags, header length) of a (Simple)Block payload."""
    b0 = data[0]
    length = 9 - b0.bit_length()
    track = int.from_bytes(data[:length], "big") & ((1 << (7 * length)) - 1)
    rel = int.from_bytes(data[length:length + 2], "big", signed=True)
    return track, rel, data[length + 2], length + 3
