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
from kinfuse.io.base import bounded_lines
from kinfuse.io.output import Output
from kinfuse.io.values import (
    WORLD_POSITION_LIMIT_MM,
    as_array,
    as_dict,
    as_int,
    as_list,
    as_timestamp,
    check_limit,
)
from kinfuse.skeleton import K4ABT32, JointSet, joint_set

VERSION = 1
# A truth frame is about 2 kB a person; a line past this is not one (an endless line would
# otherwise be read into memory whole).
MAX_LINE_BYTES = 16 << 20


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
        try:
            self.file = open(self.path, "rb")
        except FileNotFoundError:
            raise FormatError(self.path, None, "file not found") from None
        try:
            try:
                self.header = orjson.loads(self.file.readline(MAX_LINE_BYTES))
            except orjson.JSONDecodeError as e:
                raise FormatError(self.path, "line 1", f"header is not JSON ({e})") from None
            if not isinstance(self.header, dict) or self.header.get("kinfuse") != "truth":
                raise FormatError(self.path, "line 1",
                                  'expected a header {"kinfuse": "truth", ...}')
            self.joint_set = joint_set(self.header.get("joint_set", "k4abt32"), self.path,
                                       "line 1")
            sensors = self.header.get("sensors", [])
            if not isinstance(sensors, list) or not all(isinstance(x, str) for x in sensors):
                raise FormatError(self.path, "line 1", "sensors must be a list of sensor ids")
            self.sensors = list(sensors)
        except BaseException:
            self.file.close()
            raise

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.file.close()

    def __iter__(self):
        J = self.joint_set.n_joints
        for lineno, line in bounded_lines(self.file, self.path, MAX_LINE_BYTES, first=2):
            if not line.strip():
                continue
            where = f"line {lineno}"
            try:
                rec = orjson.loads(line)
            except orjson.JSONDecodeError as e:
                raise FormatError(self.path, where, f"not a truth frame ({e})") from None
            rec = as_dict(rec, self.path, where, "a truth frame")
            if "timestamp_usec" not in rec or "people" not in rec:
                raise FormatError(self.path, where, "a truth frame needs timestamp_usec and people")
            ts = as_timestamp(rec["timestamp_usec"], self.path, where)
            people = as_list(rec["people"], self.path, where, "people")
            ids, pos, sources, flipped = [], [], [], []
            for p in people:
                p = as_dict(p, self.path, where, "a person")
                ids.append(as_int(p.get("person"), self.path, where, "person"))
                pos.append(as_array(p.get("joint_positions"), (J, 3), self.path, where,
                                    "joint_positions"))
                check_limit(pos[-1], WORLD_POSITION_LIMIT_MM, self.path, where,
                            "joint_positions", " mm")
                src = as_dict(p.get("sources", {}), self.path, where, "sources")
                sources.append({str(k): as_int(v, self.path, where, "a source body id")
                                for k, v in src.items()})
                flips = as_list(p.get("flipped", []), self.path, where, "flipped")
                if not all(isinstance(f, str) for f in flips):
                    raise FormatError(self.path, where, "flipped must list sensor ids")
                flipped.append(list(flips))
            yield TruthFrame(ts, np.array(ids, np.int64),
                             np.array(pos, float).reshape(len(people), J, 3), sources, flipped)


class TruthWriter:
    """Write truth/people.jsonl atomically; a context manager."""

    def __init__(self, path, sensors: list[str], people: list[int], joint_set_: JointSet = K4ABT32):
        self.out = Output(path)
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
