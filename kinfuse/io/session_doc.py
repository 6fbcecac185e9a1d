"""session.json of a recorded session (written by kinfuse.record.session), read strictly.

Every path it names must stay inside the session directory: relative, no `..`, and not a
symlink that leads out. A document of the wrong shape is a FormatError naming the key.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

from kinfuse.errors import FormatError
from kinfuse.io.base import read_json

SESSION_FILE = "session.json"


@dataclass
class SessionSensor:
    id: str
    serial: str | None
    bodies: Path | None  # inside the session directory
    mkv: Path | None
    entry: dict  # the whole entry, for the fields only some readers need (depth_mode, ...)


@dataclass
class SessionDoc:
    folder: Path
    status: str | None
    sensors: list[SessionSensor]
    truth: dict[str, Path] = field(default_factory=dict)  # "people" / "extrinsics" -> path
    doc: dict = field(default_factory=dict)


def inside(folder: Path, name, doc_path, where: str) -> Path:
    """`folder / name` for a relative path name that stays inside folder, else a FormatError."""
    if not isinstance(name, str) or not name or "\0" in name:
        raise FormatError(doc_path, where, "must be a file name inside the session directory")
    rel = PurePosixPath(name.replace("\\", "/"))
    if len(name) > 4096 or any(len(part.encode()) > 255 for part in rel.parts):
        raise FormatError(doc_path, where, "is longer than a file name can be")
    if rel.is_absolute() or ".." in rel.parts or os.path.isabs(name):
        raise FormatError(doc_path, where, f"{name!r} points outside the session directory")
    path = folder / rel
    root = os.path.realpath(folder)
    if os.path.commonpath([root, os.path.realpath(path)]) != root:
        raise FormatError(doc_path, where, f"{name!r} leads outside the session directory")
    return path


def _optional_name(entry: dict, key: str, folder: Path, doc_path, where: str) -> Path | None:
    value = entry.get(key)
    if value is None:
        return None
    return inside(folder, value, doc_path, f"{where}.{key}")


def read_session(folder) -> SessionDoc | None:
    """The session.json of `folder`, validated; None when there is none."""
    folder = Path(folder)
    doc_path = folder / SESSION_FILE
    if not doc_path.is_file():
        return None
    doc = read_json(doc_path)
    if not isinstance(doc, dict):
        raise FormatError(doc_path, None, "expected a JSON object")
    status = doc.get("status")
    if status is not None and not isinstance(status, str):
        raise FormatError(doc_path, "status", "must be a string")
    sensors = doc.get("sensors", [])
    if isinstance(sensors, dict):  # {id: entry}, as older writers had it
        if not all(isinstance(v, dict) for v in sensors.values()):
            raise FormatError(doc_path, "sensors", "every sensor must be an object")
        sensors = [dict(v, id=k) for k, v in sensors.items()]
    if not isinstance(sensors, list):
        raise FormatError(doc_path, "sensors", "must be a list of sensors")
    bodies = doc.get("bodies", {})  # {id: file}, as fuse.synthetic writes it
    if not isinstance(bodies, dict):
        raise FormatError(doc_path, "bodies", "must be an object of sensor id -> file name")
    out, seen = [], set()
    for k, entry in enumerate(sensors):
        where = f"sensors[{k}]"
        if isinstance(entry, str):
            entry = {"id": entry}
            if entry["id"] in bodies:
                entry["bodies"] = bodies[entry["id"]]
        if not isinstance(entry, dict):
            raise FormatError(doc_path, where, "must be an object")
        sid = entry.get("id")
        if not isinstance(sid, str) or not sid:
            raise FormatError(doc_path, f"{where}.id", "must be a sensor id (a string)")
        if sid in seen:
            raise FormatError(doc_path, f"{where}.id", f"sensor {sid!r} is listed twice")
        seen.add(sid)
        serial = entry.get("serial")
        if serial is not None and not isinstance(serial, (str, int)) or isinstance(serial, bool):
            raise FormatError(doc_path, f"{where}.serial", "must be a string")
        out.append(SessionSensor(sid, None if serial is None else str(serial),
                                 _optional_name(entry, "bodies", folder, doc_path, where),
                                 _optional_name(entry, "mkv", folder, doc_path, where), entry))
    truth = doc.get("truth") or {}
    if not isinstance(truth, dict):
        raise FormatError(doc_path, "truth", "must be an object of file names")
    truth_paths = {}
    for key, value in truth.items():
        if key in ("people", "extrinsics"):
            truth_paths[key] = inside(folder, value, doc_path, f"truth.{key}")
    return SessionDoc(folder, status, out, truth_paths, doc)
