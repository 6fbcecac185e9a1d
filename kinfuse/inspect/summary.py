"""What is in a file: one summary dict per input (and a top-view picture), for `kinfuse inspect`."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from kinfuse.errors import FormatError
from kinfuse.io import detect_kind, open_stream, stream_sensors
from kinfuse.skeleton import Confidence


def inspect_path(path, progress=None) -> list[dict]:
    """Summaries of one input: a file gives one (several for a multi-sensor MCAP), a session
    directory gives one per file it holds."""
    p = Path(path)
    if p.is_dir() and (p / "batch.json").is_file():
        return [summarize_batch(p)]
    if p.is_dir():
        from kinfuse.io.session_doc import read_session

        read_session(p)  # a session.json of the wrong shape, or naming files outside, is bad input
        files = session_tree_files(p)
        if not files:
            raise FormatError(p, None, "directory holds no kinfuse, MKV or MCAP files")
        return [s for f in files for s in inspect_path(f, progress)]
    kind = detect_kind(p)
    if kind == "mkv":
        return [summarize_mkv(p)]
    if kind == "extrinsics":
        return [summarize_extrinsics(p)]
    if kind == "truth":
        return [summarize_truth(p)]
    if kind == "fused_jsonl":
        return [summarize_fused(p, progress)]
    if kind == "mcap" and _is_fused_mcap(p):
        return [summarize_fused(p, progress)]
    if kind == "mcap":
        return [summarize_stream(p, sensor=s, progress=progress) for s in stream_sensors(p)] or [
            {"path": str(p), "kind": "mcap", "sensors": []}
        ]
    return [summarize_stream(p, progress=progress)]


def summarize_batch(folder: Path) -> dict:
    """The study table of a `kinfuse batch` output directory: one row per session."""
    from kinfuse.io.batch_doc import read_batch

    sessions = read_batch(folder)
    rows = []
    for name, s in sessions.items():
        calib = s.get("calibration") or {}
        fuse = s.get("fuse") or {}
        sensors = [d for d in (calib.get("sensors") or {}).values() if isinstance(d, dict)]

        def worst(key, sensors=sensors):
            values = [d[key] for d in sensors if isinstance(d.get(key), int | float)]
            return max(values) if values else None

        rows.append({"session": name, "status": s.get("status"), "frames": fuse.get("frames"),
                     "people": fuse.get("people"), "method": calib.get("method"),
                     "rms_mm": worst("residual_rms_mm"), "sigma_mm": worst("sigma_trans_mm"),
                     "sigma_deg": worst("sigma_rot_deg"),
                     "loop_deg": calib.get("loop_closure_worst_deg"),
                     "flip_repairs": fuse.get("flip_repaired_bodies"),
                     "warnings": len(calib.get("warnings") or []) + len(fuse.get("warnings") or []),
                     "error": s.get("error")})
    count = {k: sum(r["status"] == k for r in rows) for k in ("ok", "failed", "skipped")}
    return {"path": str(folder), "kind": "batch", "sessions": len(rows), **count, "rows": rows}


def _is_fused_mcap(p: Path) -> bool:
    from kinfuse.io.mcap import McapFile

    with McapFile(p) as mcap:
        return "/fused/bodies" in mcap.topics()


def session_tree_files(p: Path) -> list[Path]:
    """The inspectable files of a directory and its subdirectories, except those of a nested
    session (a subdirectory with its own session.json, such as sample_data/room): that is a
    session of its own, inspected by naming it."""
    nested = {d for d in p.rglob("session.json") if d.parent != p}
    roots = [d.parent for d in nested]
    return sorted(f for f in p.rglob("*") if f.is_file() and inspectable(f)
                  and not any(r in f.parents for r in roots))


def inspectable(f: Path) -> bool:
    """A file of a session directory worth reading: not session.json, not a file being written
    (.partial), not one we may not read."""
    name = f.name
    if name.endswith(".partial") or name == "session.json" or not f.is_file():
        return False
    return name.endswith((".jsonl", ".mkv", ".mcap", ".skeleton")) or (
        name.endswith(".json") and _json_kind_ok(f)
    )


def _json_kind_ok(f: Path) -> bool:
    try:
        return detect_kind(f) in ("extrinsics", "k4abt_json")
    except FormatError:
        return False


# --- timing statistics shared by every time series -----------------------------------------------


def timing_stats(timestamps_usec: np.ndarray) -> dict:
    """Duration, mean fps, gaps and dropped frames, out-of-order and duplicated timestamps."""
    t = np.asarray(timestamps_usec, dtype=np.int64)
    stats = {"frames": int(len(t))}
    if len(t) < 2:
        return stats | {"duration_s": 0.0, "mean_fps": None, "gaps": 0, "dropped_frames": 0,
                        "out_of_order": 0, "duplicate_timestamps": 0}
    d = np.diff(t)
    forward = d[d > 0]
    period = float(np.median(forward)) if len(forward) else 0.0
    gaps = forward[forward > 1.5 * period] if period else forward[:0]
    duration = (t.max() - t.min()) / 1e6
    return stats | {
        "duration_s": round(float(duration), 3),
        "mean_fps": round((len(t) - 1) / duration, 2) if duration > 0 else None,
        "frame_period_usec": round(period, 1),
        "gaps": int(len(gaps)),
        "dropped_frames": int(np.sum(np.round(gaps / period) - 1)) if period else 0,
        "longest_gap_ms": round(float(gaps.max()) / 1e3, 1) if len(gaps) else 0.0,
        "out_of_order": int(np.sum(d < 0)),
        "duplicate_timestamps": int(np.sum(d == 0)),
    }


# --- per kind ------------------------------------------------------------------------------------


def summarize_stream(path, sensor: str | None = None, progress=None, keep_trajectories=False) -> dict:
    """A body stream in any format: timing, bodies per frame, joint confidences, body ids."""
    times, counts, ids = [], [], set()
    conf_hist = np.zeros(4, np.int64)
    pelvis_xyz, pelvis_ids = [], []
    spine = np.zeros(3)  # sum of confident pelvis-to-neck directions: which way is up
    with open_stream(path, sensor=sensor) as stream:
        info = stream.info
        pelvis = info.joint_set.pelvis_index
        neck = neck_index(info.joint_set)
        for i, frame in enumerate(stream):
            times.append(frame.timestamp_usec)
            counts.append(frame.n_bodies)
            if frame.n_bodies:
                ids.update(frame.ids.tolist())
                conf_hist += np.bincount(frame.confidence.ravel(), minlength=4)[:4]
                if keep_trajectories:
                    pelvis_xyz.append(frame.positions_mm[:, pelvis])
                    pelvis_ids.append(frame.ids)
                    spine += spine_sum(frame.positions_mm, frame.confidence, pelvis, neck)
            if progress and i % 500 == 0:
                progress(*read_so_far(stream, path, i))
        warnings = list(stream.warnings)
        dropped_joints = stream.dropped_joints
    counts = np.asarray(counts, dtype=np.int64)
    total = int(conf_hist.sum())
    summary = {
        "path": str(path),
        "kind": info.format,
        "sensor": info.sensor,
        "joint_set": info.joint_set.name,
        "frame": info.frame,
        "time_offset_usec": info.time_offset_usec,
        "has_timestamps": info.has_timestamps,
        **timing_stats(np.asarray(times)),
        "bodies_per_frame": {str(k): int(v) for k, v in enumerate(np.bincount(counts)) if v}
        if len(counts) else {},
        "body_ids": sorted(int(i) for i in ids),
        "joint_confidence": {c.name: int(conf_hist[c]) for c in Confidence},
        "joint_confidence_share": {c.name: round(conf_hist[c] / total, 4) if total else 0.0
                                   for c in Confidence},
        "dropped_nan_joints": int(dropped_joints),
        "warnings": warnings,
    }
    if keep_trajectories:
        summary["_pelvis"] = (np.concatenate(pelvis_xyz) if pelvis_xyz else np.zeros((0, 3)),
                              np.concatenate(pelvis_ids) if pelvis_ids else np.zeros(0, int))
        summary["_spine"] = spine
    return summary


def neck_index(joint_set) -> int:
    names = joint_set.joint_names
    return joint_set.index("NECK" if "NECK" in names else "Neck")


def spine_sum(positions_mm: np.ndarray, confidence: np.ndarray, pelvis: int, neck: int):
    """The sum of the unit pelvis-to-neck directions of bodies confident at both: people's
    spines point up on average, whatever they do (kinfuse/fuse/up.py says why)."""
    ok = (confidence[:, pelvis] >= Confidence.MEDIUM) & (confidence[:, neck] >= Confidence.MEDIUM)
    if not ok.any():
        return np.zeros(3)
    v = positions_mm[ok, neck] - positions_mm[ok, pelvis]
    n = np.linalg.norm(v, axis=1, keepdims=True)
    return (v / np.where(n > 0, n, 1.0)).sum(0)


def summarize_mkv(path) -> dict:
    from kinfuse.io.mkv import MkvReader

    with MkvReader(path) as mkv:
        times = np.array([t for t, _ in mkv.depth_frames()], dtype=np.int64)
        imu = mkv.imu_samples()
        d = mkv.calibration.depth
        summary = {
            "path": str(path),
            "kind": "mkv",
            "serial": mkv.serial,
            "sensor": mkv.serial,
            "depth_mode": mkv.depth_mode,
            "color_mode": mkv.color_mode,
            "wired_sync_mode": mkv.wired_sync_mode,
            "start_offset_usec": mkv.start_offset_ns // 1000,
            "subordinate_delay_usec": mkv.subordinate_delay_ns // 1000,
            "depth_delay_usec": mkv.depth_delay_ns // 1000,
            "tracks": mkv.tracks,
            "depth_intrinsics": None if d is None else {  # none at depth mode OFF
                "width": d.width, "height": d.height, "fx": round(d.fx, 4), "fy": round(d.fy, 4),
                "cx": round(d.cx, 4), "cy": round(d.cy, 4)},
            "depth_frames": int(len(times)),
            **timing_stats(times),
            "imu_samples": int(len(imu)),
            "warnings": list(mkv.warnings),
        }
    return summary


def summarize_extrinsics(path) -> dict:
    from kinfuse.geometry import rotation_angle_deg
    from kinfuse.io.extrinsics import read_extrinsics

    ext = read_extrinsics(path)
    names = ext.sensors
    poses = np.stack([ext.pose(s) for s in names])
    pairs = []
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            rel = np.linalg.inv(poses[i]) @ poses[j]
            pairs.append({
                "sensors": [names[i], names[j]],
                "distance_mm": round(float(np.linalg.norm(poses[i][:3, 3] - poses[j][:3, 3])), 1),
                "angle_deg": round(float(rotation_angle_deg(rel[:3, :3])), 2),
            })
    return {
        "path": str(path),
        "kind": "extrinsics",
        "world": ext.world,
        "sensors": {
            s: {"position_mm": np.round(poses[k][:3, 3], 1).tolist(),
                "view_direction": np.round(poses[k][:3, 2], 4).tolist(),
                **{key: v for key, v in ext.diagnostics.get(s, {}).items()}}
            for k, s in enumerate(names)
        },
        "pairs": pairs,
    }


def summarize_truth(path) -> dict:
    from kinfuse.io.truth import TruthReader

    times, people = [], set()
    with TruthReader(path) as reader:
        for f in reader:
            times.append(f.timestamp_usec)
            people.update(f.person_ids.tolist())
        sensors = reader.sensors
    return {"path": str(path), "kind": "truth", "sensors": sensors,
            "people": sorted(int(p) for p in people), **timing_stats(np.asarray(times))}


def read_so_far(reader, path, frames: int) -> tuple[int, int | None]:
    """(bytes read, file size) of a reader with a file, else (frames, None): for progress."""
    try:
        return min(reader.file.tell(), os.path.getsize(path)), os.path.getsize(path)
    except (AttributeError, OSError, ValueError):
        return frames, None


def summarize_fused(path, progress=None) -> dict:
    """A fused JSONL or fused MCAP (its /fused/bodies): timing, people, sources per person."""
    from kinfuse.io.fused import FusedReader

    times, ids, isolated, relabelled, bodies, sources = [], set(), 0, 0, 0, {}
    path = str(path)
    with FusedReader(path) as reader:
        for i, frame in enumerate(reader):
            if progress and i % 500 == 0:
                progress(*read_so_far(reader, path, i))
            times.append(frame.timestamp_usec)
            bodies += frame.n_people
            ids.update(frame.ids.tolist())
            isolated += int(frame.isolated.sum())
            relabelled += int(frame.relabelled.sum())
            for person in frame.sources:
                n = str(len(person))
                sources[n] = sources.get(n, 0) + 1
        info, warnings = reader.info, list(reader.warnings)
    return {"path": path, "kind": "fused", "sensors": info.sensors,
            "joint_set": info.joint_set.name, **timing_stats(np.asarray(times)),
            "people": len(ids), "person_ids": sorted(ids), "person_frames": bodies,
            "isolated_share": round(isolated / bodies, 4) if bodies else 0.0,
            "relabelled_share": round(relabelled / bodies, 4) if bodies else 0.0,
            "sources_per_person": dict(sorted(sources.items())), "warnings": warnings}
