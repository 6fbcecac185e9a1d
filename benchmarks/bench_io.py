"""Body-stream IO: JSONL read rate (2 and 6 bodies per frame, one core), write rate, the other
readers' rates, the fused JSONL writer against orjson.dumps, and peak memory reading 1-minute vs
10-minute streams (must not grow).

Layouts: the same 6-body frames in kinfuse's own compact layout, in Python json.dumps' (spaces
after separators), with keys shuffled, with 17-significant-digit floats, and with the optional
fields missing: per-line cost of the reader (into the frame arrays) for each, against its own
layout (target: within 20%), and against orjson.loads alone and the general path (orjson plus
walking the lists into arrays, what any library that builds Python objects must do); msgspec's
typed decoder is measured too when it is installed.

Read rates are medians of repeated full reads of a file written by BodiesJsonlWriter (so the
numbers include orjson parsing, validation and building the frame arrays). Peak memory is the
ru_maxrss of a fresh subprocess that only opens and reads the stream.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import orjson

from kinfuse.io.bodies_jsonl import BodiesJsonlReader, BodiesJsonlWriter
from kinfuse.io.fused import FusedFrame, FusedJsonlWriter
from kinfuse.io.k4abt_json import K4abtJsonReader
from kinfuse.io.mcap import McapBodyReader, McapCaptureWriter
from kinfuse.skeleton import K4ABT32, BodyFrame

FPS = 30
TARGET_FPS = 20_000  # 2 bodies per frame, one core
MEMORY_GROWTH_MB = 5.0  # 10 min may not need more than this over 1 min


def _pool(n_bodies: int, size: int = 64) -> list[BodyFrame]:
    """Frames shaped like real tracking output: people ~2.5 m away, unit quaternions."""
    rng = np.random.default_rng(n_bodies)
    frames = []
    for i in range(size):
        pos = rng.normal(0, 400, (n_bodies, 32, 3)) + [0, 0, 2500]
        q = rng.normal(size=(n_bodies, 32, 4))
        q /= np.linalg.norm(q, axis=-1, keepdims=True)
        conf = rng.choice([1, 2, 2, 2], (n_bodies, 32)).astype(np.uint8)
        frames.append(BodyFrame(0, i, np.arange(n_bodies), pos, q, conf))
    return frames


def _frames(n_bodies: int, n_frames: int):
    pool = _pool(n_bodies)
    for i in range(n_frames):
        f = pool[i % len(pool)]
        yield BodyFrame(1_000_000 + i * 33_333, i, f.ids, f.positions_mm, f.quat_wxyz, f.confidence)


def write_jsonl(path: Path, n_bodies: int, n_frames: int) -> float:
    """Write a stream; returns frames/s."""
    t0 = time.perf_counter()
    with BodiesJsonlWriter(path, "bench") as w:
        for f in _frames(n_bodies, n_frames):
            w.write(f)
    return n_frames / (time.perf_counter() - t0)


def write_offline_processor(path: Path, n_bodies: int, n_frames: int) -> None:
    """offline_processor layout (keys sorted, frames before joint_names), written frame by frame."""
    with open(path, "w") as out:
        out.write('{"bone_list": [], "frames": [')
        for i, f in enumerate(_frames(n_bodies, n_frames)):
            bodies = [{"body_id": int(b), "joint_orientations": f.quat_wxyz[k].tolist(),
                       "joint_positions": f.positions_mm[k].tolist()} for k, b in enumerate(f.ids)]
            out.write(("," if i else "") + json.dumps(
                {"bodies": bodies, "frame_id": i, "num_bodies": len(bodies),
                 "timestamp_usec": f.timestamp_usec}))
        out.write('], "joint_names": ' + json.dumps(list(K4ABT32.joint_names))
                  + ', "k4abt_sdk_version": "1.1.2", "source_file": "bench.mkv"}\n')


def write_mcap(path: Path, n_bodies: int, n_frames: int) -> None:
    with McapCaptureWriter(path) as w:
        w.add_sensor("bench", None)
        for f in _frames(n_bodies, n_frames):
            w.write_bodies("bench", f)


def read_rate(reader_cls, path: Path, repeats: int) -> tuple[float, float]:
    """Median frames/s of full reads: (per CPU second of this process, per wall second).

    The CPU-time rate is what one core delivers; the wall-clock rate also counts the time other
    processes on this shared machine took the core away.
    """
    cpu, wall = [], []
    for _ in range(repeats):
        c0, w0 = time.process_time(), time.perf_counter()
        n = 0
        with reader_cls(path) as r:
            for _frame in r:
                n += 1
        cpu.append(n / (time.process_time() - c0))
        wall.append(n / (time.perf_counter() - w0))
    return float(np.median(cpu)), float(np.median(wall))


def loads_rate(path: Path, repeats: int) -> float:
    """Median frames/s of orjson.loads over every frame line of a stream (CPU time)."""
    rates = []
    for _ in range(repeats):
        c0 = time.process_time()
        n = 0
        with open(path, "rb") as f:
            f.readline()
            for line in f:
                orjson.loads(line)
                n += 1
        rates.append(n / (time.process_time() - c0))
    return float(np.median(rates))


def _shuffled(value, rng):
    if isinstance(value, dict):
        items = list(value.items())
        rng.shuffle(items)
        return {k: _shuffled(v, rng) for k, v in items}
    return [_shuffled(v, rng) for v in value] if isinstance(value, list) else value


def write_layouts(tmp: Path, n_frames: int) -> dict[str, Path]:
    """The same 6-body frames in five layouts a valid body stream may have."""
    own = tmp / "own.bodies.jsonl"
    write_jsonl(own, 6, n_frames)
    lines = own.read_bytes().splitlines()
    header, recs = lines[0], [orjson.loads(line) for line in lines[1:]]
    rng = np.random.default_rng(7)
    rewrites = {
        "json.dumps": lambda r: json.dumps(r),
        "json.dumps, keys shuffled": lambda r: json.dumps(_shuffled(r, rng)),
        "json.dumps, 17-digit floats": lambda r: json.dumps({**r, "bodies": [
            {**b, "joint_positions": (np.array(b["joint_positions"]) / 3).tolist(),
             "joint_orientations": (np.array(b["joint_orientations"]) / 3).tolist()}
            for b in r["bodies"]]}),
        "json.dumps, optional fields missing": lambda r: json.dumps({
            "timestamp_usec": r["timestamp_usec"], "bodies": [
                {"body_id": b["body_id"], "joint_positions": b["joint_positions"]}
                for b in r["bodies"]]}),
    }
    paths = {"kinfuse's own": own}
    for name, fn in rewrites.items():
        paths[name] = tmp / f"{len(paths)}.bodies.jsonl"
        paths[name].write_text(header.decode() + "\n" + "".join(fn(r) + "\n" for r in recs))
    return paths


def _general_reader(path: Path):
    """The reader with its fast path off: orjson plus walking the lists into arrays."""
    from kinfuse.io.body_lines import BodyLineParser

    reader = BodiesJsonlReader(path)
    reader_parse = BodyLineParser.parse
    BodyLineParser.parse = lambda self, *a: None
    try:
        yield from reader
    finally:
        BodyLineParser.parse = reader_parse
        reader.close()


def _msgspec_loop(path: Path):
    """msgspec's typed decoder into structs, then the same walk into arrays (None: absent)."""
    try:
        import msgspec
    except ImportError:
        return None

    Body = msgspec.defstruct("Body", [
        ("body_id", int), ("joint_positions", list[tuple[float, float, float]]),
        ("joint_orientations", list[tuple[float, float, float, float]] | None, None),
        ("joint_confidences", list[int] | None, None)])
    Frame = msgspec.defstruct("Frame", [("timestamp_usec", int), ("bodies", list[Body]),
                                        ("frame_id", int | None, None)])
    decode = msgspec.json.Decoder(Frame).decode

    def loop():
        with open(path, "rb") as f:
            f.readline()
            for line in f:
                fr = decode(line)
                b = fr.bodies
                pos = np.array([x.joint_positions for x in b], np.float64)
                if b and b[0].joint_orientations is not None:
                    np.array([x.joint_orientations for x in b], np.float64)
                if b and b[0].joint_confidences is not None:
                    np.array([x.joint_confidences for x in b], np.uint8)
                yield pos
    return loop


def layout_costs(paths: dict[str, Path], n_frames: int, repeats: int) -> list[dict]:
    """Median CPU microseconds per line, interleaved: the reader, orjson.loads alone, the
    general path, msgspec; on each layout."""
    def cost(make) -> float:
        c0 = time.process_time()
        n = sum(1 for _ in make())
        assert n == n_frames
        return (time.process_time() - c0) / n * 1e6

    ways = {"reader": lambda p: lambda: BodiesJsonlReader(p),
            "orjson.loads alone": lambda p: lambda: _loads_lines(p),
            "orjson + arrays (general path)": lambda p: lambda: _general_reader(p)}
    got: dict[tuple[str, str], list[float]] = {}
    for _ in range(repeats):
        for layout, path in paths.items():
            for way, make in ways.items():
                got.setdefault((layout, way), []).append(cost(make(path)))
            ms = _msgspec_loop(path)
            if ms is not None:
                got.setdefault((layout, "msgspec typed + arrays"), []).append(cost(ms))
    med = {k: float(np.median(v)) for k, v in got.items()}
    own = med["kinfuse's own", "reader"]
    rows = []
    for layout in paths:
        us = med[layout, "reader"]
        row = {"name": f"JSONL read, 6 bodies, {layout} layout (CPU time)", "value": round(us, 1),
               "unit": "us/line"}
        if layout != "kinfuse's own":
            row.update(target=f"<= {1.2 * own:.1f} (1.2x own)", ok=us <= 1.2 * own)
        others = ", ".join(f"{way} {med[layout, way]:.1f}" for way in
                           ("orjson.loads alone", "orjson + arrays (general path)",
                            "msgspec typed + arrays") if (layout, way) in med)
        row["note"] = f"{layout}: reader {us:.1f} us/line; {others} us/line"
        rows.append(row)
    return rows


def _loads_lines(path: Path):
    with open(path, "rb") as f:
        f.readline()
        for line in f:
            yield orjson.loads(line)


def _fused_frames(n_frames: int):
    """Fused frames of 6 people seen by two sensors (one relabelled body, one isolated)."""
    pool = _pool(6)
    sources = [[("kinect_a", k, False), ("kinect_b", k + 1, k == 2)] for k in range(5)]
    sources.append([("kinect_a", 5, False)])
    isolated, relabelled = np.arange(6) == 5, np.arange(6) == 2
    for i in range(n_frames):
        f = pool[i % len(pool)]
        yield FusedFrame(1_000_000 + i * 33_333, np.arange(6) + 1, f.positions_mm, f.quat_wxyz,
                         f.confidence, sources, isolated, relabelled)


def fused_write_times(path: Path, n_frames: int, repeats: int) -> tuple[float, float]:
    """Median CPU seconds per frame: FusedJsonlWriter.write, and orjson.dumps of the same
    records (as parsed back from the written file) to a file, flushed per line alike."""
    frames = list(_fused_frames(n_frames))
    ours, theirs = [], []
    for _ in range(repeats):
        w = FusedJsonlWriter(path, K4ABT32, ["kinect_a", "kinect_b"])
        c0 = time.process_time()
        for f in frames:
            w.write(f)
        ours.append((time.process_time() - c0) / n_frames)
        w.commit()
    with open(path, "rb") as f:
        f.readline()
        records = [orjson.loads(line) for line in f]
    for _ in range(repeats):
        with open(path.with_suffix(".orjson"), "wb") as o:
            c0 = time.process_time()
            for rec in records:
                o.write(orjson.dumps(rec) + b"\n")
                o.flush()
            theirs.append((time.process_time() - c0) / n_frames)
    return float(np.median(ours)), float(np.median(theirs))


_PEAK = """
import resource, sys
from {module} import {cls}
with {cls}(sys.argv[1]) as r:
    n = sum(1 for _ in r)
print(n, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
"""


def peak_rss_mb(module: str, cls: str, path: Path) -> tuple[int, float]:
    """(frames read, peak RSS in MB) of a fresh interpreter reading the whole stream."""
    out = subprocess.run([sys.executable, "-c", _PEAK.format(module=module, cls=cls), str(path)],
                         check=True, capture_output=True, text=True).stdout.split()
    return int(out[0]), int(out[1]) / 1024.0


def run(quick: bool = False) -> list[dict]:
    rows: list[dict] = []
    repeats = 3 if quick else 5
    with tempfile.TemporaryDirectory(prefix="kinfuse-bench-io-") as tmp:
        tmp = Path(tmp)
        for n_bodies, n_frames in ((2, 3000 if quick else 10_000), (6, 1000 if quick else 3000)):
            path = tmp / f"b{n_bodies}.bodies.jsonl"
            write_fps = write_jsonl(path, n_bodies, n_frames)
            fps, wall_fps = read_rate(BodiesJsonlReader, path, repeats)
            row = {"name": f"JSONL read, {n_bodies} bodies/frame (CPU time)", "value": round(fps),
                   "unit": "frames/s"}
            if n_bodies == 2:
                row.update(target=f">= {TARGET_FPS}", ok=fps >= TARGET_FPS,
                           note=f"JSONL read: {path.stat().st_size / n_frames / 1024:.1f} KiB per "
                                f"2-body frame, {n_frames} frames, median of {repeats} reads in "
                                "one thread; frames per CPU second of the reading process (one "
                                "core), and per wall second, which on this shared machine also "
                                "counts other engineers' jobs")
            rows.append(row)
            rows.append({"name": f"JSONL read, {n_bodies} bodies/frame (wall clock)",
                         "value": round(wall_fps), "unit": "frames/s"})
            if n_bodies == 6:
                floor = loads_rate(path, repeats)
                rows.append({"name": "JSONL read time vs orjson.loads of the same lines, "
                                     "6 bodies/frame", "value": round(floor / fps, 2), "unit": "x",
                             "note": "JSONL read vs orjson.loads: lines of any layout take the "
                                     "simdjson fast path (kinfuse.io.body_lines): "
                                     f"{1e6 / fps:.1f} us per 6-body line, reading and building "
                                     f"the arrays, vs {1e6 / floor:.1f} us for orjson.loads "
                                     "alone (which builds no arrays)"})
            rows.append({"name": f"JSONL write, {n_bodies} bodies/frame", "value": round(write_fps),
                         "unit": "frames/s"})

        n = 1000 if quick else 3000
        ours, theirs = fused_write_times(tmp / "fused.jsonl", n, repeats)
        rows.append({"name": "fused JSONL write, 6 people/frame (CPU time)",
                     "value": round(1 / ours), "unit": "frames/s"})
        rows.append({"name": "fused JSONL write time vs orjson.dumps of the same records, "
                             "6 people/frame", "value": round(ours / theirs, 2), "unit": "x",
                     "note": "fused JSONL write vs orjson.dumps: FusedJsonlWriter.write (orjson "
                             "of the rounded numpy arrays, OPT_SERIALIZE_NUMPY) "
                             f"{ours * 1e6:.1f} us per frame vs {theirs * 1e6:.1f} us for "
                             "orjson.dumps of the same frames parsed back into Python objects, "
                             "both written to a file and flushed per line"})
        rows += layout_costs(write_layouts(tmp, 300 if quick else 1000), 300 if quick else 1000,
                             repeats)
        offline = tmp / "offline.json"
        write_offline_processor(offline, 2, n)
        rows.append({"name": "offline_processor JSON read, 2 bodies/frame (CPU time)",
                     "value": round(read_rate(K4abtJsonReader, offline, repeats)[0]),
                     "unit": "frames/s",
                     "note": "offline_processor JSON: the rate includes the structure pass "
                             "the reader makes before the first frame"})
        capture = tmp / "capture.mcap"
        write_mcap(capture, 2, n)
        rows.append({"name": "MCAP bodies read, 2 bodies/frame (CPU time)",
                     "value": round(read_rate(lambda p: McapBodyReader(p, "bench"), capture,
                                              repeats)[0]),
                     "unit": "frames/s"})

        # Peak memory: 1-minute vs 10-minute streams must need the same memory.
        peaks = {}
        for minutes in (1, 10):
            path = tmp / f"m{minutes}.bodies.jsonl"
            write_jsonl(path, 2, minutes * 60 * FPS)
            frames, peaks[minutes] = peak_rss_mb("kinfuse.io.bodies_jsonl", "BodiesJsonlReader",
                                                 path)
            assert frames == minutes * 60 * FPS
            rows.append({"name": f"JSONL peak RSS reading {minutes} min (2 bodies)",
                         "value": round(peaks[minutes], 1), "unit": "MB"})
            path.unlink()
        growth = peaks[10] - peaks[1]
        rows.append({"name": "JSONL peak RSS growth, 10 min vs 1 min", "value": round(growth, 1),
                     "unit": "MB", "target": f"< {MEMORY_GROWTH_MB}",
                     "ok": growth < MEMORY_GROWTH_MB,
                     "note": "peak RSS: ru_maxrss of a fresh interpreter (numpy + orjson loaded) "
                             "that reads the whole stream; the 10-minute file is ~"
                             f"{10 * 60 * FPS * 4.4 / 1024:.0f} MB"})
        if not quick:
            offline_peaks = {}
            for minutes in (1, 10):
                path = tmp / f"m{minutes}.json"
                write_offline_processor(path, 2, minutes * 60 * FPS)
                _, offline_peaks[minutes] = peak_rss_mb("kinfuse.io.k4abt_json", "K4abtJsonReader",
                                                        path)
                path.unlink()
            growth = offline_peaks[10] - offline_peaks[1]
            rows.append({"name": "offline_processor JSON peak RSS growth, 10 min vs 1 min",
                         "value": round(growth, 1), "unit": "MB",
                         "target": f"< {MEMORY_GROWTH_MB}", "ok": growth < MEMORY_GROWTH_MB})
    return rows
