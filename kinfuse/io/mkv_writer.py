"""Write recordings in the Azure Kinect MKV layout (what k4arecorder writes), without the SDK.

FFmpeg's muxer cannot carry raw `b16g` VFW tracks, so this writes the Matroska elements itself
(kinfuse.io.ebml): DEPTH / IR as V_MS/VFW/FOURCC `b16g` (big-endian uint16) with a 40-byte
BITMAPINFOHEADER, an optional MJPEG COLOR track, the S_K4A/IMU track (40-byte samples), the
calibration.json attachment and the K4A_* tags; microsecond timestamps (TimecodeScale 1000).

The file is written as `<path>.partial` with an unknown-size Segment, one Cluster per capture,
flushed as it goes, so a crash loses at most the capture being written and leaves a readable
.partial. A clean close writes the Cues, patches the SeekHead, Duration and Segment size and
renames the file into place.
"""

from __future__ import annotations

import hashlib
import os
import struct
from pathlib import Path

import numpy as np

from kinfuse.camera import COLOR_RESOLUTIONS, DEPTH_MODES, normalize_color_resolution
from kinfuse.io import ebml as E
from kinfuse.io.mkv import IMU_DTYPE

TIMECODE_SCALE_NS = 1000  # block timestamps in microseconds, as k4arecorder
MAX_CLUSTER_SPAN = 32767  # block timestamps are int16 offsets from their cluster's
SEEK_HEAD_RESERVE = 160  # bytes kept at the segment start for the SeekHead written at close
DURATION_RESERVE = 11  # a Duration element: 2-byte id, 1-byte size, 8-byte float
SYNC_MODES = ("STANDALONE", "MASTER", "SUBORDINATE")


def bitmapinfoheader(width: int, height: int, bit_count: int, fourcc: bytes,
                     image_size: int) -> bytes:
    """The 40-byte Windows BITMAPINFOHEADER that V_MS/VFW/FOURCC tracks carry as CodecPrivate."""
    return struct.pack("<IiiHH4sIiiII", 40, width, height, 1, bit_count, fourcc, image_size,
                       0, 0, 0, 0)


def _uid(*parts: str) -> int:
    """A stable 64-bit UID from names, so that the same inputs give byte-identical files."""
    digest = hashlib.blake2b("/".join(parts).encode(), digest_size=8).digest()
    return int.from_bytes(digest, "big") or 1


class MkvWriter:
    """Context manager writing one sensor's capture. Atomic: `<path>.partial` until a clean
    close, which renames it to `path`; after an exception the .partial stays (it is readable)."""

    def __init__(self, path, calibration_json: bytes, serial: str,
                 depth_mode: str = "NFOV_UNBINNED", fps: int = 30, ir: bool = True,
                 imu: bool = True, wired_sync_mode: str = "STANDALONE",
                 subordinate_delay_ns: int = 0, depth_delay_ns: int = 0,
                 start_offset_ns: int = 0, color_mode: str = "OFF",
                 extra_tags: dict[str, str] | None = None):
        self.path = str(path)
        self.tmp_path = self.path + ".partial"
        mode = str(depth_mode).upper().removeprefix("K4A_DEPTH_MODE_")
        if mode != "OFF" and mode not in DEPTH_MODES:
            raise ValueError(f"unknown depth mode {depth_mode!r}")
        if wired_sync_mode not in SYNC_MODES:
            raise ValueError(f"wired_sync_mode must be one of {', '.join(SYNC_MODES)}")
        if fps <= 0:
            raise ValueError("fps must be positive")
        self.depth_mode = mode
        self.color_mode = str(color_mode).upper()
        resolution = normalize_color_resolution(self.color_mode)
        if resolution is not None and not self.color_mode.startswith("MJPG_"):
            raise ValueError("only MJPG colour tracks can be written (color_mode MJPG_<res>)")
        self.fps = fps
        self.serial = serial
        self.start_offset_usec = start_offset_ns // 1000
        self.frames_written = 0
        self.imu_samples_written = 0
        self.bytes_written = 0
        self.closed = False

        # Tracks in k4arecorder's order; numbers count from 1 over the tracks present.
        self._tracks: dict[str, dict] = {}
        frame_ns = round(1e9 / fps)
        if resolution is not None:
            w, h = COLOR_RESOLUTIONS[resolution][2]
            self._add_track("COLOR", "K4A_COLOR_MODE", self.color_mode, w, h,
                            bitmapinfoheader(w, h, 24, b"MJPG", 0), frame_ns)
        if mode not in ("OFF", "PASSIVE_IR"):
            w, h = DEPTH_MODES[mode][2]
            self._add_track("DEPTH", "K4A_DEPTH_MODE", mode, w, h,
                            bitmapinfoheader(w, h, 16, b"b16g", w * h * 2), frame_ns)
        if ir and mode != "OFF":
            w, h = DEPTH_MODES[mode][2]
            self._add_track("IR", "K4A_IR_MODE", "PASSIVE" if mode == "PASSIVE_IR" else "ACTIVE",
                            w, h, bitmapinfoheader(w, h, 16, b"b16g", w * h * 2), frame_ns)
        if imu:
            self._add_track("IMU", "K4A_IMU_MODE", "ON", 0, 0, b"", 0)
        self._attachment_uid = _uid(serial, "calibration.json")

        global_tags = [("K4A_DEPTH_DELAY_NS", str(int(depth_delay_ns))),
                       ("K4A_WIRED_SYNC_MODE", wired_sync_mode)]
        if wired_sync_mode == "SUBORDINATE" or subordinate_delay_ns:
            global_tags.append(("K4A_SUBORDINATE_DELAY_NS", str(int(subordinate_delay_ns))))
        global_tags += list((extra_tags or {}).items())
        global_tags += [("K4A_DEVICE_SERIAL_NUMBER", serial),
                        ("K4A_START_OFFSET_NS", str(int(start_offset_ns)))]
        self._global_tags = global_tags

        self._pending: list[tuple[int, int, bytes, bool]] = []  # (ts, track, payload, group)
        self._cues: list[tuple[int, int, int]] = []  # (time, track, cluster position)
        self._last_ts: int | None = None
        self._first_ts: int | None = None

        Path(self.path).parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.tmp_path, "wb")
        try:
            self._write_header(bytes(calibration_json))
        except BaseException:
            self._file.close()
            raise

    # -- layout ----------------------------------------------------------------------------------

    def _add_track(self, name, mode_tag, mode_value, width, height, codec_private, frame_ns):
        self._tracks[name] = {"number": len(self._tracks) + 1, "uid": _uid(self.serial, name),
                              "mode_tag": mode_tag, "mode": mode_value, "width": width,
                              "height": height, "codec_private": codec_private,
                              "frame_ns": frame_ns}

    def _track_entry(self, name: str, t: dict) -> bytes:
        children = [E.uint(E.TRACK_NUMBER, t["number"]), E.uint(E.TRACK_UID, t["uid"])]
        if name == "IMU":
            children += [E.uint(E.TRACK_TYPE, E.TRACK_TYPE_SUBTITLE),
                         E.text(E.CODEC_ID, "S_K4A/IMU"), E.text(E.TRACK_NAME, name)]
        else:
            children += [E.uint(E.TRACK_TYPE, E.TRACK_TYPE_VIDEO),
                         E.text(E.CODEC_ID, "V_MS/VFW/FOURCC"), E.text(E.TRACK_NAME, name),
                         E.element(E.CODEC_PRIVATE, t["codec_private"]),
                         E.uint(E.DEFAULT_DURATION, t["frame_ns"]),
                         E.master(E.VIDEO, E.uint(E.PIXEL_WIDTH, t["width"]),
                                  E.uint(E.PIXEL_HEIGHT, t["height"]))]
        return E.master(E.TRACK_ENTRY, *children)

    def _tags(self) -> bytes:
        def tag(name, value, targets=b""):
            return E.master(E.TAG, E.element(E.TARGETS, targets),
                            E.master(E.SIMPLE_TAG, E.text(E.TAG_NAME, name),
                                     E.text(E.TAG_STRING, value)))

        out = []
        for name, t in self._tracks.items():
            target = E.text(E.TARGET_TYPE, "TRACK") + E.uint(E.TAG_TRACK_UID, t["uid"])
            out.append(tag(f"K4A_{name}_TRACK", str(t["uid"]), target))
            out.append(tag(t["mode_tag"], t["mode"], target))
        for name, value in self._global_tags:
            out.append(tag(name, value))
        target = E.text(E.TARGET_TYPE, "ATTACHMENT") + E.uint(E.TAG_ATTACHMENT_UID,
                                                              self._attachment_uid)
        out.append(tag("K4A_CALIBRATION_FILE", "calibration.json", target))
        return E.master(E.TAGS, *out)

    def _write_header(self, calibration_json: bytes) -> None:
        from kinfuse import __version__

        header = E.master(E.EBML, E.uint(E.EBML_VERSION, 1), E.uint(E.EBML_READ_VERSION, 1),
                          E.uint(E.EBML_MAX_ID_LENGTH, 4), E.uint(E.EBML_MAX_SIZE_LENGTH, 8),
                          E.text(E.DOC_TYPE, "matroska"), E.uint(E.DOC_TYPE_VERSION, 2),
                          E.uint(E.DOC_TYPE_READ_VERSION, 2))
        self._write(header)
        self._segment_size_pos = self.bytes_written + 4
        self._write(E.encode_id(E.SEGMENT) + E.unknown_size(8))
        self._segment_start = self.bytes_written
        self._write(E.void(SEEK_HEAD_RESERVE))
        self._positions = {}  # top-level id -> position relative to the segment data

        info_children = E.uint(E.TIMECODE_SCALE, TIMECODE_SCALE_NS) + \
            E.text(E.MUXING_APP, f"kinfuse-{__version__}") + \
            E.text(E.WRITING_APP, f"kinfuse-{__version__}") + \
            E.text(E.TITLE, "Azure Kinect")
        info = E.encode_id(E.INFO) + E.encode_size(len(info_children) + DURATION_RESERVE, 8)
        self._positions[E.INFO] = self.bytes_written - self._segment_start
        self._write(info + info_children)
        self._duration_pos = self.bytes_written
        self._write(E.void(DURATION_RESERVE))

        for eid, body in (
            (E.TRACKS, E.master(E.TRACKS, *(self._track_entry(n, t)
                                            for n, t in self._tracks.items()))),
            (E.ATTACHMENTS, E.master(E.ATTACHMENTS, E.master(
                E.ATTACHED_FILE, E.text(E.FILE_NAME, "calibration.json"),
                E.text(E.FILE_MIME_TYPE, "application/octet-stream"),
                E.element(E.FILE_DATA, calibration_json),
                E.uint(E.FILE_UID, self._attachment_uid)))),
            (E.TAGS, self._tags()),
        ):
            self._positions[eid] = self.bytes_written - self._segment_start
            self._write(body)
        self._file.flush()

    def _write(self, data: bytes) -> None:
        self._file.write(data)
        self.bytes_written += len(data)

    # -- blocks and clusters -------------------------------------------------------------------

    def _block_ts(self, timestamp_usec: int) -> int:
        ts = int(timestamp_usec) - self.start_offset_usec
        if ts < 0:
            raise ValueError(f"timestamp {timestamp_usec} us is before the start offset "
                             f"{self.start_offset_usec} us")
        return ts

    def _add_block(self, ts: int, track: str, payload: bytes, group: bool = False) -> None:
        if self._pending:
            lo = min(self._pending[0][0], ts)
            hi = max(self._pending[-1][0], ts)
            if hi - lo > MAX_CLUSTER_SPAN:
                self._flush_cluster()
        self._pending.append((ts, self._tracks[track]["number"], payload, group))
        self._pending.sort(key=lambda b: b[0])  # stable: keeps DEPTH before IR at one time
        self._first_ts = ts if self._first_ts is None else min(self._first_ts, ts)
        self._last_ts = ts if self._last_ts is None else max(self._last_ts, ts)

    def _flush_cluster(self) -> None:
        if not self._pending:
            return
        blocks, self._pending = self._pending, []
        cluster_ts = blocks[0][0]
        parts = [E.uint(E.TIMECODE, cluster_ts)]
        cue_track = next((t["number"] for t in self._tracks.values() if t["frame_ns"]), None)
        cue_time = None
        for ts, number, payload, group in blocks:
            head = E.encode_size(number) + struct.pack(">hB", ts - cluster_ts, 0 if group else 0x80)
            if group:  # IMU samples go in a BlockGroup with a duration, as k4arecorder
                block = E.encode_id(E.BLOCK) + E.encode_size(len(head) + len(payload))
                duration = E.uint(E.BLOCK_DURATION, 1)
                body_len = len(block) + len(head) + len(payload) + len(duration)
                parts += [E.encode_id(E.BLOCK_GROUP) + E.encode_size(body_len), block, head,
                          payload, duration]
            else:
                parts += [E.encode_id(E.SIMPLE_BLOCK) + E.encode_size(len(head) + len(payload)),
                          head, payload]
            if number == cue_track and cue_time is None:
                cue_time = ts
        size = sum(len(p) for p in parts)
        position = self.bytes_written - self._segment_start
        self._write(E.encode_id(E.CLUSTER) + E.encode_size(size))
        self._file.writelines(parts)
        self.bytes_written += size
        self._file.flush()  # a crash loses at most the capture being written
        if cue_time is not None:
            self._cues.append((cue_time, cue_track, position))

    # -- public API ------------------------------------------------------------------------------

    def write_capture(self, timestamp_usec_device: int, depth: np.ndarray | None = None,
                      ir: np.ndarray | None = None, color: bytes | None = None) -> None:
        """One capture: depth and IR as (H, W) uint16 at the writer's mode, color as an encoded
        (MJPEG) image; all share the device timestamp (microseconds)."""
        if self.closed:
            raise ValueError("write to a closed MkvWriter")
        ts = self._block_ts(timestamp_usec_device)
        for name, image in (("DEPTH", depth), ("IR", ir)):
            if image is None:
                continue
            if name not in self._tracks:
                raise ValueError(f"this writer has no {name} track")
            t = self._tracks[name]
            img = np.asarray(image)
            if img.shape != (t["height"], t["width"]):
                raise ValueError(f"{name} image is {img.shape[1]}x{img.shape[0]}, the track is "
                                 f"{t['width']}x{t['height']}")
            if not np.issubdtype(img.dtype, np.integer):
                raise ValueError(f"{name} image must be integer (uint16 mm), got {img.dtype}")
            self._add_block(ts, name, img.astype(">u2", copy=False).tobytes())
        if color is not None:
            if "COLOR" not in self._tracks:
                raise ValueError("this writer has no COLOR track (color_mode is OFF)")
            self._add_block(ts, "COLOR", bytes(color))
        self.frames_written += 1

    def write_imu(self, samples) -> None:
        """IMU samples (K, 8): acc_timestamp_ns, ax, ay, az, gyro_timestamp_ns, gx, gy, gz; one
        block per sample at its accelerometer time."""
        if self.closed:
            raise ValueError("write to a closed MkvWriter")
        if "IMU" not in self._tracks:
            raise ValueError("this writer has no IMU track")
        s = np.asarray(samples, dtype=np.float64).reshape(-1, 8)
        rec = np.empty(len(s), dtype=IMU_DTYPE)
        rec["acc_ts"] = s[:, 0].astype(np.uint64)
        rec["acc"] = s[:, 1:4]
        rec["gyro_ts"] = s[:, 4].astype(np.uint64)
        rec["gyro"] = s[:, 5:8]
        raw = rec.tobytes()
        size = IMU_DTYPE.itemsize
        for i, acc_ns in enumerate(rec["acc_ts"]):
            self._add_block(self._block_ts(int(acc_ns) // 1000), "IMU",
                            raw[i * size:(i + 1) * size], group=True)
        self.imu_samples_written += len(s)

    def close(self) -> None:
        """Finish the file (cues, sizes, seek head) and rename it into place."""
        if self.closed:
            return
        try:
            self._flush_cluster()
            self._finish()
            self._file.close()
            os.replace(self.tmp_path, self.path)
        finally:
            self.closed = True
            if not self._file.closed:
                self._file.close()

    def abandon(self) -> None:
        """Stop after a failure: keep what was written in the .partial, do not rename."""
        if self.closed:
            return
        self.closed = True
        try:
            self._flush_cluster()
        finally:
            self._file.close()

    def _finish(self) -> None:
        f = self._file
        if self._cues:
            self._positions[E.CUES] = self.bytes_written - self._segment_start
            points = [E.master(E.CUE_POINT, E.uint(E.CUE_TIME, t),
                               E.master(E.CUE_TRACK_POSITIONS, E.uint(E.CUE_TRACK, track),
                                        E.uint(E.CUE_CLUSTER_POSITION, pos)))
                      for t, track, pos in self._cues]
            self._write(E.master(E.CUES, *points))
        end = self.bytes_written
        # k4arecorder's Duration is the last block's timestamp.
        f.seek(self._duration_pos)
        f.write(E.double(E.DURATION, float(self._last_ts or 0)))
        seek_head = E.master(E.SEEK_HEAD, *(
            E.master(E.SEEK, E.element(E.SEEK_ID, E.encode_id(eid)), E.uint(E.SEEK_POSITION, pos))
            for eid, pos in self._positions.items()))
        if len(seek_head) + 2 > SEEK_HEAD_RESERVE:
            raise AssertionError("SeekHead reserve too small")
        f.seek(self._segment_start)
        f.write(seek_head + E.void(SEEK_HEAD_RESERVE - len(seek_head)))
        f.seek(self._segment_size_pos)
        f.write(E.encode_size(end - self._segment_start, 8))
        f.seek(end)
        f.flush()
        os.fsync(f.fileno())

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:
            self.abandon()


__all__ = ["MkvWriter", "bitmapinfoheader"]
