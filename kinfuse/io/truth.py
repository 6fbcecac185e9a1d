"""Ground truth of a simulated session: `truth/people.jsonl` (true joints per person per frame).

Header: {"kinfuse": "truth", "version": 1, "joint_set": "k4abt32", "units": "mm", "frame": "world",
"sensors": [...], "people": [person ids]}. Every further line, one instant on the master clock:
{"timestamp_usec": int, "people": [{"person": int, "joint_positions": [[x, y, z] x J],
"sources": {"<sensor>": body_id, ...}}]} where `sources` maps each sensor whose body stream reports
this person at this instant to the body_id it uses (absent when the sensor does not report them),
and optional "flipped": ["<sensor>", ...] for sensors that report the person left/right swapped.
The true sensor poses are `truth/extrinsics.json` (extrinsics format, same world frame).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import orjson

from kinfuse.errors import FormatError
from kinfuse.io.base import AtomicOutput
from kinfuse.skeleton import K4ABT32, JointSet, joint_set

VERSION = 1


@dataclass
class TruthFrame:
    timestamp_usec: int
    person_ids: np.ndarray  # (P,)
    positions_mm: np.ndarray  # (P, J, 3), world frame
    sources: list[dict[str, int]]  # per person: sensor -> body_id
    flipped: list[list[str]] = field(default_factory=list)  # per person: sensors reporting it mirrored


class TruthReader:
    """Stream TruthFrames from truth/people.jsonl; a context manager."""

    def __init__(self, path):
        self.path = str(path)
        self.file = open(self.path, "rb")
        try:
            self.header = orjson.loads(self.file.readline())
        except orjson.JSONDecodeError as e:
            raise FormatError(self.path, "line 1", f"header is not JSON ({e})") from None
        if not isinstance(self.header, dict) or self.header.get("kinfuse") != "truth":
            raise FormatError(self.path, "line 1", 'expected a header {"kinfuse": "truth", ...}')
        self.joint_set = joint_set(self.header.get("joint_set", "k4abt32"), self.path, "line 1")
        self.sensors = list(self.header.get("sensors", []))

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.file.close()

    def __iter__(self):
        J = self.joint_set.n_joints
        for lineno, line in enumerate(self.file, start=2):
            if not line.strip():
                continue
            try:
                rec = orjson.loads(line)
                people = rec["people"]
                ids = np.array([p["person"] for p in people], dtype=np.int64)
                pos = np.array([p["joint_positions"] for p in people], dtype=float).reshape(len(people), J, 3)
                sources = [{k: int(v) for k, v in p.get("sources", {}).items()} for p in people]
                flipped = [list(p.get("flipped", [])) for p in people]
                yield TruthFrame(int(rec["timestamp_usec"]), ids, pos, sources, flipped)
            except (orjson.JSONDecodeError, KeyError, TypeError, ValueError) as e:
                raise FormatError(self.path, f"line {lineno}", f"not a truth frame ({e})") from None


class TruthWriter:
    """Write truth/people.jsonl atomically; a context manager."""

    def __init__(self, path, sensors: list[str], people: list[int], joint_set_: JointSet = K4ABT32):
        self.out = AtomicOutput(path)
        header = {"kinfuse": "truth", "version": VERSION, "joint_set": joint_set_.name,
                  "units": "mm", "frame": "world", "sensors": sensors, "people": people}
        self.out.file.write(orjson.dumps(header) + b"\n")

    def write(self, frame: TruthFrame):
        people = []
        for i, pid in enumerate(frame.person_ids):
            person = {"person": int(pid), "joint_positions": np.round(frame.positions_mm[i], 2),
                      "sources": frame.sources[i]}
            if frame.flipped and frame.flipped[i]:
                person["flipped"] = frame.flipped[i]
            people.append(person)
        rec = {"timestamp_usec": int(frame.timestamp_usec), "people": people}
        self.out.file.write(orjson.dumps(rec, option=orjson.OPT_SERIALIZE_NUMPY) + b"\n")

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.out.__exit__(*exc)
