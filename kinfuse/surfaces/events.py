"""The one event vocabulary (docs/surfaces.md): what an application takes as clicks.

`{"event": NAME, "timestamp_usec": T, "id": PERSON, ...}` with NAME one of person_entered,
person_left, pointing_start, pointing_end, touch, dwell, zone_entered, zone_left. Events are
decided by the per-person state machines (kinfuse.surfaces.gestures, fields), which carry the
hysteresis and minimum holds; this module only names and formats them.
"""

from __future__ import annotations

import orjson

from kinfuse.io.output import Output

NAMES = ("person_entered", "person_left", "pointing_start", "pointing_end", "touch", "dwell",
         "zone_entered", "zone_left")


def event(name: str, t_usec: int, pid: int, **fields) -> dict:
    assert name in NAMES  # a programming error, not input
    return {"event": name, "timestamp_usec": int(t_usec), "id": int(pid), **fields}


class EventsWriter:
    """Events as JSONL, atomically (kinfuse.io.output); `flush()` after each frame live."""

    def __init__(self, path):
        self.out = Output(path)
        self.count = 0

    def write(self, events: list[dict]) -> None:
        for e in events:
            self.out.file.write(orjson.dumps(e) + b"\n")
        self.count += len(events)

    def flush(self) -> None:
        self.out.file.flush()

    def commit(self) -> None:
        self.out.commit()

    def abandon(self) -> None:
        self.out.abandon()
