"""What a batch will do: one task per session directory, named by the directory, and whether
its outputs are already there for the same inputs and options (then it is skipped)."""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field
from pathlib import Path

import orjson

from kinfuse import __version__
from kinfuse.errors import FormatError, UsageError
from kinfuse.io.session_doc import read_session

SUMMARY = "summary.json"
EXTRINSICS = "extrinsics.json"
FORMATS = ("jsonl", "mcap")
HASH_CHUNK = 1 << 20


@dataclass(frozen=True)
class SessionTask:
    """One session's work, everything a worker needs (picklable: it crosses to Dask workers)."""

    name: str
    input: str  # the session directory
    out_dir: str  # OUT_DIR/<name>
    streams: tuple[str, ...]  # the body streams session.json lists, in its order
    method: str | None  # calibrate with this method, or
    extrinsics: str | None  # use these extrinsics for every session
    fuse_options: dict = field(default_factory=dict, hash=False)  # fuse_streams keywords
    format: str = "jsonl"
    key: str = ""  # hash of the inputs' bytes and the options: equal key, same outputs

    @property
    def fused_name(self) -> str:
        return f"fused.{self.format}"


@dataclass
class BatchPlan:
    out_dir: Path
    tasks: list[SessionTask]  # to run
    skipped: dict[str, dict]  # name -> the summary of its earlier, identical run


def plan_batch(sessions, out_dir, method: str | None = "auto", extrinsics=None,
               fuse_options: dict | None = None, output_format: str = "jsonl") -> BatchPlan:
    """Check every session directory (before any work) and hash what each task reads.

    Refuses (UsageError, exit 2): no sessions, a path that is no session directory, two
    sessions of the same name (their outputs would collide), an unknown format."""
    if not sessions:
        raise UsageError("give session directories to process")
    if output_format not in FORMATS:
        raise UsageError(f"--format {output_format!r}: expected jsonl or mcap")
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise UsageError(f"{out_dir}: exists and is not a directory")
    fuse_options = dict(fuse_options or {})
    names: dict[str, str] = {}
    tasks, skipped = [], {}
    ext_digest = _file_digest(extrinsics) if extrinsics is not None else None
    area_digest = _file_digest(fuse_options["area"]) if fuse_options.get("area") else None
    for session in sessions:
        folder = Path(session)
        name = folder.resolve().name
        if name in names:
            raise UsageError(f"{folder} and {names[name]} have the same name {name!r}: their "
                             f"outputs would both go to {out_dir / name}; rename one")
        names[name] = str(folder)
        streams, read = _session_inputs(folder)
        options = {"method": None if extrinsics is not None else method,
                   "extrinsics": ext_digest, "area": area_digest, "fuse": fuse_options,
                   "format": output_format,
                   "kinfuse": __version__}
        key = _key(folder, read, options)
        task = SessionTask(name=name, input=str(folder), out_dir=str(out_dir / name),
                           streams=tuple(streams), method=options["method"],
                           extrinsics=None if extrinsics is None else str(extrinsics),
                           fuse_options=fuse_options, format=output_format, key=key)
        done = _finished(task)
        if done is not None:
            skipped[name] = done
        else:
            tasks.append(task)
    return BatchPlan(out_dir, tasks, skipped)


def _session_inputs(folder: Path) -> tuple[list[str], list[Path]]:
    """(the body streams to fuse, every file calibrate and fuse read) of a session directory."""
    if not folder.is_dir():
        raise UsageError(f"{folder}: not a directory (give session directories written by "
                         "kinfuse record)")
    session = read_session(folder)
    if session is None:
        raise UsageError(f"{folder}: no session.json (not a session directory written by "
                         "kinfuse record)")
    streams = [str(s.bodies) for s in session.sensors if s.bodies is not None]
    if len(streams) < 2:
        raise FormatError(str(folder / "session.json"), "sensors",
                          f"lists {len(streams)} body stream(s); fusing needs two or more")
    read = [folder / "session.json"]
    for s in session.sensors:
        read += [p for p in (s.bodies, s.mkv) if p is not None and p.is_file()]
    return streams, read


def _file_digest(path) -> str:
    h = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            while chunk := f.read(HASH_CHUNK):
                h.update(chunk)
    except OSError as e:
        raise UsageError(f"{path}: cannot read ({e.strerror or e})") from None
    return h.hexdigest()


def _key(folder: Path, read: list[Path], options: dict) -> str:
    """Content, not modification times: a copied or re-checked-out session is still done."""
    h = hashlib.sha256(orjson.dumps(options, option=orjson.OPT_SORT_KEYS))
    for path in read:
        h.update(os.path.relpath(path, folder).encode() + b"\0")
        h.update(_file_digest(path).encode())
    return h.hexdigest()


def _finished(task: SessionTask) -> dict | None:
    """The earlier summary when that run had the same key and left every output."""
    out = Path(task.out_dir)
    try:
        summary = orjson.loads((out / SUMMARY).read_bytes())
    except (OSError, orjson.JSONDecodeError):
        return None
    if not isinstance(summary, dict) or summary.get("key") != task.key:
        return None
    if not all((out / n).is_file() for n in (EXTRINSICS, task.fused_name)):
        return None
    return summary
