"""OUT_DIR/batch.json of `kinfuse batch`: every session's status, error and figures, rewritten
(atomically) as each session ends, so a killed batch still says what finished."""

from __future__ import annotations

from pathlib import Path

import orjson

from kinfuse.errors import FormatError
from kinfuse.io.output import Output

BATCH_FILE = "batch.json"
MAX_BYTES = 64 << 20  # thousands of sessions' figures are a few MB
STATUSES = ("ok", "failed", "skipped")


def write_batch(out_dir, sessions: dict[str, dict]) -> None:
    doc = {"kinfuse": "batch", "version": 1, "sessions": sessions}
    with Output(Path(out_dir) / BATCH_FILE) as f:
        f.write(orjson.dumps(doc, option=orjson.OPT_INDENT_2) + b"\n")


def read_batch(path) -> dict[str, dict]:
    """The sessions of a batch.json (or of the directory holding one), checked."""
    path = Path(path)
    if path.is_dir():
        path = path / BATCH_FILE
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_BYTES + 1)
    except OSError as e:
        raise FormatError(str(path), None, f"cannot read ({e.strerror or e})") from None
    if len(data) > MAX_BYTES:
        raise FormatError(str(path), None, f"is larger than {MAX_BYTES >> 20} MB")
    try:
        doc = orjson.loads(data)
    except orjson.JSONDecodeError as e:
        raise FormatError(str(path), None, f"is not JSON ({e})") from None
    if not isinstance(doc, dict) or doc.get("kinfuse") != "batch":
        raise FormatError(str(path), "kinfuse", "is not \"batch\"")
    if doc.get("version") != 1:
        raise FormatError(str(path), "version", f"{doc.get('version')!r} is not 1")
    sessions = doc.get("sessions")
    if not isinstance(sessions, dict):
        raise FormatError(str(path), "sessions", "must be an object of sessions by name")
    for name, s in sessions.items():
        if not isinstance(s, dict) or s.get("status") not in STATUSES:
            raise FormatError(str(path), f"sessions.{name}.status",
                              f"must be one of {', '.join(STATUSES)}")
    return sessions
