"""Azure Kinect MKV recordings (k4arecorder layout) read without the SDK.

Frames, tags and the calibration attachment come from FFmpeg through PyAV. A light EBML walk
over the file (element headers only, no payloads) adds what FFmpeg does not say: the Matroska
codec ids, per-track block counts and where a truncated file was cut, so that a damaged
recording yields the frames before the damage plus a warning with the count lost.

Device time of a block = its timestamp (microseconds) + K4A_START_OFFSET_NS / 1000.
"""

from __future__ import annotations

import os
import struct
from array import array
from collections.abc import Iterator
from dataclasses import dataclass, field
from fractions import Fraction

import numpy as np

from kinfuse.camera import CameraCalibration, normalize_color_resolution
from kinfuse.errors import FormatError
from kinfuse.io import ebml as E

IMU_SAMPLE = struct.Struct("<Q3fQ3f")  # acc_timestamp_ns, acc xyz m/s^2, gyro_timestamp_ns, gyro
IMU_DTYPE = np.dtype([("acc_ts", "<u8"), ("acc", "<f4", 3), ("gyro_ts", "<u8"), ("gyro", "<f4", 3)])
DEPTH_FOURCC = b"b16g"
TOP_LEVEL_NAMES = {E.SEEK_HEAD: "SeekHead", E.INFO: "Info", E.TRACKS: "Tracks",
                   E.CLUSTER: "Cluster", E.CUES: "Cues", E.ATTACHMENTS: "Attachments",
                   E.TAGS: "Tags", E.CHAPTERS: "Chapters", E.VOID: "Void"}


@dataclass
class TrackInfo:
    """One Matroska track as the EBML walk saw it."""

    number: int
    uid: int = 0
    type: int = 0
    codec_id: str = ""
    name: str = ""
    codec_private: bytes = b""
    width: int = 0
    height: int = 0
    default_duration_ns: int = 0
    blocks: int = 0  # complete blocks found
    cut_blocks: int = 0  # a block the cut went through
    first_ts: int | None = None  # block timestamps, in TimecodeScale units
    last_ts: int | None = None
    times: array = field(default_factory=lambda: array("q"))  # every block's, 8 bytes each

    @property
    def fourcc(self) -> str:
        cp = self.codec_private
        return cp[16:20].decode("latin-1") if len(cp) >= 20 else ""


@dataclass
class Structure:
    """What the EBML walk found: layout, tracks, and whether (and where) the file is cut."""

    file_size: int
    segment_offset: int = 0
    segment_size: int | None = None  # None: unknown size (a writer that did not finish)
    timecode_scale_ns: int = 1_000_000
    duration: float | None = None  # in TimecodeScale units
    tracks: dict[int, TrackInfo] = field(default_factory=dict)
    top_level: list[tuple[int, int]] = field(default_factory=list)  # (id, offset)
    tags: list[tuple[str, int, str, str]] = field(default_factory=list)  # target, uid, name, value
    attachments: list[tuple[str, str, int]] = field(default_factory=list)  # name, mime, bytes
    clusters: int = 0
    has_cues: bool = False
    cut_at: int | None = None  # byte offset of the element the file ends inside
    cut_in: str | None = None  # what it was ("Cluster", "Block", ...)


def scan_structure(path) -> Structure:
    """Walk the EBML element headers of an MKV file (cheap: seeks over every payload)."""
    size = os.path.getsize(path)
    st = Structure(file_size=size)
    with open(path, "rb") as f:
        head = f.read(4)
        if head != E.encode_id(E.EBML):
            raise FormatError(path, "byte 0", "not a Matroska/MKV file (no EBML header)")
        f.seek(0)
        try:
            eid, esize, hl = E.read_header(f, 0)
            pos = hl + esize
            f.seek(pos)
            eid, ssize, hl = E.read_header(f, pos)
        except E.EbmlError as e:
            raise FormatError(path, f"byte {e.offset}", "cut inside the Matroska header") from None
        if eid != E.SEGMENT:
            raise FormatError(path, f"byte {pos}", "expected a Matroska Segment")
        st.segment_offset = pos + hl
        st.segment_size = None if ssize == E.UNKNOWN_SIZE else ssize
        end = size if ssize == E.UNKNOWN_SIZE else st.segment_offset + ssize
        try:
            _scan_segment(f, st, st.segment_offset, min(end, size))
        except E.EbmlError as e:  # a damaged Info, Tracks, Tags or Attachments element
            raise FormatError(path, f"byte {e.offset}",
                              f"damaged Matroska header element ({e.args[0].split(': ', 1)[-1]})") \
                from None
        if end > size:
            _mark_cut(st, pos, "Segment")  # cut between two elements
    return st


def _scan_segment(f, st: Structure, start: int, end: int) -> None:
    pos = start
    while pos < end:
        f.seek(pos)
        try:
            eid, esize, hl = E.read_header(f, pos)
        except E.EbmlError:
            _mark_cut(st, pos, "element header")
            return
        st.top_level.append((eid, pos))
        data_start = pos + hl
        if esize == E.UNKNOWN_SIZE:
            if eid != E.CLUSTER:
                _mark_cut(st, pos, "unknown-size element")
                return
            pos = _scan_cluster(f, st, data_start, None, end)
            continue
        data_end = data_start + esize
        if data_end > st.file_size:
            _mark_cut(st, pos, TOP_LEVEL_NAMES.get(eid, f"element 0x{eid:X}"))
            if eid == E.CLUSTER:
                _scan_cluster(f, st, data_start, st.file_size, end)
            return
        if eid == E.INFO:
            _scan_info(f, st, data_start, data_end)
        elif eid == E.TRACKS:
            _scan_tracks(f, st, data_start, data_end)
        elif eid == E.CLUSTER:
            _scan_cluster(f, st, data_start, data_end, end)
        elif eid == E.CUES:
            st.has_cues = True
        elif eid == E.TAGS:
            _scan_tags(f, st, data_start, data_end)
        elif eid == E.ATTACHMENTS:
            _scan_attachments(f, st, data_start, data_end)
        pos = data_end


def _children(f, start: int, end: int):
    for eid, off, hl, size in E.iter_elements(f, start, end):
        if size == E.UNKNOWN_SIZE or off + hl + size > end:
            raise E.EbmlError(off, "child element overruns its parent")
        yield eid, off + hl, size


def _scan_info(f, st: Structure, start: int, end: int) -> None:
    for eid, off, size in _children(f, start, end):
        if eid == E.TIMECODE_SCALE:
            st.timecode_scale_ns = E.decode_uint(E.read_payload(f, off, size)) or 1_000_000
        elif eid == E.DURATION:
            st.duration = E.decode_float(E.read_payload(f, off, size))


def _scan_tags(f, st: Structure, start: int, end: int) -> None:
    for eid, off, size in _children(f, start, end):
        if eid != E.TAG:
            continue
        target, uid, simple = "", 0, []
        for cid, coff, csize in _children(f, off, off + size):
            if cid == E.TARGETS:
                for tid, toff, tsize in _children(f, coff, coff + csize):
                    data = E.read_payload(f, toff, tsize)
                    if tid == E.TARGET_TYPE:
                        target = data.decode("utf-8", "replace")
                    elif tid in (E.TAG_TRACK_UID, E.TAG_ATTACHMENT_UID):
                        uid = E.decode_uint(data)
            elif cid == E.SIMPLE_TAG:
                name = value = ""
                for tid, toff, tsize in _children(f, coff, coff + csize):
                    if tid in (E.TAG_NAME, E.TAG_STRING):
                        text = E.read_payload(f, toff, tsize).decode("utf-8", "replace")
                        name, value = (text, value) if tid == E.TAG_NAME else (name, text)
                simple.append((name, value))
        st.tags += [(target, uid, name, value) for name, value in simple]


def _scan_attachments(f, st: Structure, start: int, end: int) -> None:
    for eid, off, size in _children(f, start, end):
        if eid != E.ATTACHED_FILE:
            continue
        name = mime = ""
        nbytes = 0
        for cid, coff, csize in _children(f, off, off + size):
            if cid == E.FILE_NAME:
                name = E.read_payload(f, coff, csize).decode("utf-8", "replace")
            elif cid == E.FILE_MIME_TYPE:
                mime = E.read_payload(f, coff, csize).decode("utf-8", "replace")
            elif cid == E.FILE_DATA:
                nbytes = csize
        st.attachments.append((name, mime, nbytes))


def _scan_tracks(f, st: Structure, start: int, end: int) -> None:
    for eid, off, size in _children(f, start, end):
        if eid != E.TRACK_ENTRY:
            continue
        t = TrackInfo(number=0)
        for cid, coff, csize in _children(f, off, off + size):
            if cid == E.VIDEO:
                for vid, voff, vsize in _children(f, coff, coff + csize):
                    if vid == E.PIXEL_WIDTH:
                        t.width = E.decode_uint(E.read_payload(f, voff, vsize))
                    elif vid == E.PIXEL_HEIGHT:
                        t.height = E.decode_uint(E.read_payload(f, voff, vsize))
                continue
            if csize > 4096 and cid != E.CODEC_PRIVATE:
                continue
            data = E.read_payload(f, coff, csize)
            if cid == E.TRACK_NUMBER:
                t.number = E.decode_uint(data)
            elif cid == E.TRACK_UID:
                t.uid = E.decode_uint(data)
            elif cid == E.TRACK_TYPE:
                t.type = E.decode_uint(data)
            elif cid == E.CODEC_ID:
                t.codec_id = data.decode("ascii", "replace")
            elif cid == E.TRACK_NAME:
                t.name = data.decode("utf-8", "replace")
            elif cid == E.CODEC_PRIVATE:
                t.codec_private = data
            elif cid == E.DEFAULT_DURATION:
                t.default_duration_ns = E.decode_uint(data)
        st.tracks[t.number] = t


def _mark_cut(st: Structure, pos: int, what: str) -> None:
    if st.cut_at is None:  # keep the outermost element the file ends inside
        st.cut_at, st.cut_in = pos, what


def _scan_cluster(f, st: Structure, start: int, end: int | None, segment_end: int) -> int:
    """Count the blocks of one cluster; returns where the next top-level element starts.
    `end` None: an unknown-size cluster, ended by the next top-level element."""
    st.clusters += 1
    limit = min(st.file_size if end is None else end, st.file_size)
    cluster_ts = 0
    pos = start
    while pos < limit:
        f.seek(pos)
        try:
            eid, esize, hl = E.read_header(f, pos)
        except E.EbmlError:
            _mark_cut(st, start, "Cluster")
            return st.file_size
        if end is None and eid in E.TOP_LEVEL_IDS:
            return pos
        if esize == E.UNKNOWN_SIZE:
            _mark_cut(st, pos, "unknown-size element in a Cluster")
            return st.file_size
        data_start, data_end = pos + hl, pos + hl + esize
        if eid == E.TIMECODE:
            cluster_ts = E.decode_uint(E.read_payload(f, data_start, min(esize, 8)))
        elif eid in (E.SIMPLE_BLOCK, E.BLOCK_GROUP):
            _count_block(f, st, eid, data_start, data_end, cluster_ts)
        if data_end > st.file_size:
            _mark_cut(st, pos, "Block")
            return st.file_size
        pos = data_end
    if end is None:
        return limit
    return end


def _count_block(f, st: Structure, eid: int, start: int, end: int, cluster_ts: int) -> None:
    block_start = start
    if eid == E.BLOCK_GROUP:
        f.seek(start)
        try:
            bid, bsize, hl = E.read_header(f, start)
        except E.EbmlError:
            return
        if bid != E.BLOCK:
            return
        block_start = start + hl
    f.seek(block_start)
    head = f.read(12)
    if len(head) < 4:
        return
    track, rel, _flags, _ = E.decode_block_header(head)
    t = st.tracks.get(track)
    if t is None:
        t = st.tracks[track] = TrackInfo(number=track)
    if end > st.file_size:
        t.cut_blocks += 1
        return
    ts = cluster_ts + rel
    t.blocks += 1
    t.first_ts = ts if t.first_ts is None else min(t.first_ts, ts)
    t.last_ts = ts if t.last_ts is None else max(t.last_ts, ts)
    t.times.append(ts)


def _open_av(path, structure: Structure | None = None):
    import av

    try:
        return av.open(str(path))
    except UnicodeDecodeError:  # PyAV decodes the tags while it opens the file
        raise FormatError(path, "Tags", "a tag, track or attachment name is not UTF-8") from None
    except av.error.FFmpegError as e:
        if structure is not None and structure.cut_at is not None:
            raise FormatError(path, f"byte {structure.file_size}",
                              f"file is cut inside the {structure.cut_in} at byte "
                              f"{structure.cut_at}, before any frame") from None
        raise FormatError(path, None, f"FFmpeg cannot open it as Matroska ({e})") from None


def _pts_to_usec(pts: int, time_base: Fraction) -> int:
    return int(round(pts * time_base * 1_000_000))


class MkvReader:
    """An Azure Kinect MKV recording; use as a context manager. Streams frame by frame."""

    def __init__(self, path):
        self.path = str(path)
        if not os.path.isfile(self.path):
            raise FormatError(self.path, None, "file not found")
        self.warnings: list[str] = []
        self.structure = scan_structure(self.path)
        self._container = _open_av(self.path, self.structure)
        try:
            self._read_metadata(self._container)
        except UnicodeDecodeError:  # PyAV decodes every tag, track and attachment name
            self._container.close()
            raise FormatError(self.path, "Tags", "a tag, track or attachment name is not UTF-8") \
                from None
        self.serial = self.tags.get("K4A_DEVICE_SERIAL_NUMBER")
        self.depth_mode = self.tags.get("K4A_DEPTH_MODE", "OFF")
        self.color_mode = self.tags.get("K4A_COLOR_MODE", "OFF")

    def _read_metadata(self, c) -> None:
        self.tags: dict[str, str] = dict(c.metadata)
        self._stream_by_name: dict[str, int] = {}
        self.calibration_json: bytes | None = None
        for s in c.streams:
            md = dict(s.metadata)
            if s.type == "attachment":
                if md.get("filename") == "calibration.json" or "K4A_CALIBRATION_FILE" in md:
                    self.calibration_json = bytes(s.data)
            elif md.get("title"):
                self._stream_by_name[md["title"]] = s.index
            for k, v in md.items():
                if k.startswith("K4A_"):
                    self.tags.setdefault(k, v)
        self.ir_mode = self.tags.get("K4A_IR_MODE", "OFF")
        self.imu_mode = self.tags.get("K4A_IMU_MODE", "OFF")
        self.wired_sync_mode = self.tags.get("K4A_WIRED_SYNC_MODE", "STANDALONE")
        self.start_offset_ns = self._int_tag("K4A_START_OFFSET_NS")
        self.subordinate_delay_ns = self._int_tag("K4A_SUBORDINATE_DELAY_NS")
        self.depth_delay_ns = self._int_tag("K4A_DEPTH_DELAY_NS")
        self.duration_usec = int(c.duration) if c.duration is not None else 0
        self.tracks = self._track_list()
        self._calibration: CameraCalibration | None = None
        self._lost_noted: set[str] = set()
        self._truncation_warning()

    # -- metadata ----------------------------------------------------------------------------

    def _int_tag(self, name: str) -> int:
        raw = self.tags.get(name, "0")
        try:
            return int(raw)
        except ValueError:
            raise FormatError(self.path, f"tag {name}", f"expected an integer, got {raw!r}") from None

    def _track_list(self) -> list[dict]:
        out = []
        by_name = {t.name: t for t in self.structure.tracks.values()}
        for s in self._container.streams:
            if s.type == "attachment":
                continue
            name = s.metadata.get("title", f"track{s.index}")
            t = by_name.get(name)
            entry = {"name": name, "index": s.index, "type": s.type,
                     "codec": t.codec_id if t else (s.codec_context.name if s.codec_context else ""),
                     "fourcc": t.fourcc if t else "",
                     "width": t.width if t else 0, "height": t.height if t else 0,
                     "frames": t.blocks if t else None,
                     "mode": next((v for k, v in s.metadata.items()
                                   if k.startswith("K4A_") and k.endswith("_MODE")), None)}
            if t and t.default_duration_ns:
                entry["fps"] = round(1e9 / t.default_duration_ns, 3)
            out.append(entry)
        return out

    @property
    def calibration(self) -> CameraCalibration:
        """The factory calibration at the recorded depth mode and colour resolution."""
        if self._calibration is None:
            if self.calibration_json is None:
                raise FormatError(self.path, "attachments", "no calibration.json attachment")
            try:
                color = normalize_color_resolution(self.color_mode)
            except ValueError as e:
                raise FormatError(self.path, "K4A_COLOR_MODE", str(e)) from None
            self._calibration = CameraCalibration.from_json(
                self.calibration_json,
                depth_mode=None if self.depth_mode == "OFF" else self.depth_mode,
                color_resolution=color, path=f"{self.path}:calibration.json")
        return self._calibration

    @property
    def start_offset_usec(self) -> int:
        return self.start_offset_ns // 1000

    def _truncation_warning(self) -> None:
        st = self.structure
        if st.cut_at is None:
            return
        self.warnings.append(
            f"{self.path}: file is cut at byte {st.file_size} (inside the {st.cut_in} at byte "
            f"{st.cut_at}); reading the frames before the damage")

    def frame_period_usec(self, track_name: str) -> float | None:
        """The median interval between a track's frames: the cadence the file was recorded at,
        which a gap is measured against (the fps tag is the device's nominal rate, and a
        recording may keep fewer frames than that). None with fewer than two frames."""
        t = next((x for x in self.structure.tracks.values() if x.name == track_name), None)
        if t is None or len(t.times) < 2:
            return None
        d = np.diff(np.unique(np.frombuffer(t.times, dtype=np.int64)))
        return float(np.median(d)) * self.structure.timecode_scale_ns / 1000.0

    def lost_frames(self, track_name: str) -> int:
        """Frames of a track lost to truncation: the block the cut went through plus, when the
        header declares the duration, the frames its fps says should have followed."""
        st = self.structure
        t = next((x for x in st.tracks.values() if x.name == track_name), None)
        if st.cut_at is None or t is None:
            return 0
        lost = t.cut_blocks
        firsts = [x.first_ts for x in st.tracks.values()
                  if x.default_duration_ns and x.first_ts is not None]
        first = t.first_ts if t.first_ts is not None else min(firsts, default=None)
        if st.duration and t.default_duration_ns and first is not None:
            period = t.default_duration_ns / st.timecode_scale_ns
            expected = int((st.duration - first) / period + 0.5) + 1
            lost = max(lost, expected - t.blocks)
        return lost

    # -- frames ----------------------------------------------------------------------------------

    def _packets(self, name: str):
        """(device time usec, packet) of one named track, in file order, in a fresh demuxer so
        that several iterators can run side by side."""
        import av

        if name not in self._stream_by_name:
            return
        c = _open_av(self.path)
        try:
            stream = c.streams[self._stream_by_name[name]]
            tb = stream.time_base
            offset = self.start_offset_usec
            try:
                for packet in c.demux(stream):
                    if packet.size == 0 or packet.pts is None:
                        continue  # the flush packet at end of stream
                    yield _pts_to_usec(packet.pts, tb) + offset, packet
            except av.error.FFmpegError as e:
                self.warnings.append(f"{self.path}: {name} track unreadable after the last "
                                     f"good frame ({e})")
        finally:
            c.close()
            self._note_lost(name)

    def _note_lost(self, name: str) -> None:
        lost = self.lost_frames(name)
        if lost and name not in self._lost_noted:
            self._lost_noted.add(name)
            self.warnings.append(f"{self.path}: {lost} {name} frame(s) lost to truncation")

    def _image_frames(self, name: str) -> Iterator[tuple[int, np.ndarray]]:
        t = next((x for x in self.structure.tracks.values() if x.name == name), None)
        if t is None:
            return
        if t.fourcc != DEPTH_FOURCC.decode():
            raise FormatError(self.path, f"track {name}",
                              f"expected raw b16g frames, got codec {t.codec_id} {t.fourcc!r}")
        shape, nbytes = (t.height, t.width), t.height * t.width * 2
        bad = 0
        for ts, packet in self._packets(name):
            if packet.size != nbytes:
                bad += 1
                continue
            # b16g is big-endian uint16; astype copies into native order (the packet is reused).
            img = np.frombuffer(memoryview(packet), dtype=">u2").reshape(shape)
            yield ts, img.astype(np.uint16)
        if bad:
            self.warnings.append(f"{self.path}: skipped {bad} {name} frame(s) of the wrong size")

    def captures(self) -> Iterator[tuple[int, np.ndarray | None, np.ndarray | None]]:
        """(device timestamp usec, depth or None, IR or None) per capture: the DEPTH and IR
        streams merged by timestamp (a capture's blocks share one)."""
        depth = self.depth_frames()
        ir = self.ir_frames()
        d, i = next(depth, None), next(ir, None)
        while d is not None or i is not None:
            if i is None or (d is not None and d[0] < i[0]):
                yield d[0], d[1], None
                d = next(depth, None)
            elif d is None or i[0] < d[0]:
                yield i[0], None, i[1]
                i = next(ir, None)
            else:
                yield d[0], d[1], i[1]
                d, i = next(depth, None), next(ir, None)

    def depth_frames(self) -> Iterator[tuple[int, np.ndarray]]:
        """(device timestamp usec, depth mm as uint16 (H, W)) per capture, streaming."""
        return self._image_frames("DEPTH")

    def ir_frames(self) -> Iterator[tuple[int, np.ndarray]]:
        """(device timestamp usec, IR uint16 (H, W)) per capture, streaming."""
        return self._image_frames("IR")

    def color_packets(self) -> Iterator[tuple[int, bytes]]:
        """(device timestamp usec, encoded colour frame, e.g. one MJPEG image) per capture."""
        for ts, packet in self._packets("COLOR"):
            yield ts, bytes(packet)

    def iter_imu(self) -> Iterator[np.ndarray]:
        """IMU samples in chunks (one per block) of shape (k, 8), see `imu_samples`."""
        for _, packet in self._packets("IMU"):
            data = bytes(packet)
            n = len(data) // IMU_DTYPE.itemsize
            if n == 0:
                continue
            rec = np.frombuffer(data[: n * IMU_DTYPE.itemsize], dtype=IMU_DTYPE)
            out = np.empty((n, 8))
            out[:, 0] = rec["acc_ts"]
            out[:, 1:4] = rec["acc"]
            out[:, 4] = rec["gyro_ts"]
            out[:, 5:8] = rec["gyro"]
            yield out

    def imu_samples(self, max_samples: int | None = None) -> np.ndarray:
        """(K, 8) float64: acc_timestamp_ns, ax, ay, az (m/s^2), gyro_timestamp_ns, gx, gy, gz
        (rad/s), in the IMU's own axes; the first `max_samples` when given."""
        chunks, n = [], 0
        for chunk in self.iter_imu():
            chunks.append(chunk)
            n += len(chunk)
            if max_samples is not None and n >= max_samples:
                break
        if not chunks:
            return np.empty((0, 8))
        out = np.concatenate(chunks)
        return out[:max_samples] if max_samples is not None else out

    def gravity_in_depth_frame(self, max_samples: int = 2000) -> np.ndarray:
        """Unit vector in the depth camera frame pointing the way gravity pulls (down).

        A resting accelerometer reads the reaction to gravity (pointing up); its mean over the
        first samples is rotated into the depth camera frame with the factory extrinsics."""
        samples = self.imu_samples(max_samples)
        if len(samples) == 0:
            raise FormatError(self.path, "track IMU", "no IMU samples to estimate gravity from")
        up = self.calibration.accel_to_depth_vector(samples[:, 1:4].mean(axis=0))
        norm = np.linalg.norm(up)
        if not np.isfinite(norm) or norm < 1e-6:
            raise FormatError(self.path, "track IMU", "accelerometer mean is zero")
        return -up / norm

    # -- lifetime ------------------------------------------------------------------------------

    def close(self) -> None:
        if self._container is not None:
            self._container.close()
            self._container = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __repr__(self):
        return f"MkvReader({self.path!r}, serial={self.serial}, depth_mode={self.depth_mode})"


__all__ = ["IMU_DTYPE", "MkvReader", "Structure", "TrackInfo", "scan_structure"]
