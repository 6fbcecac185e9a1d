"""Extrinsics JSON: every sensor's pose in one world frame (4x4 row-major, translation in mm).

`world.units` says what the translations are in: "mm" (what kinfuse writes; also when the key
is absent), "cm" or "m" (converted to mm on reading, and the world then says "mm"). Anything
else (an empty string, null, a number, "in") is refused in one line naming the file and the
field: a pose read in the wrong unit puts every sensor 10 or 1000 times too near. At most
MAX_SENSORS sensors and MAX_DOC_BYTES bytes (docs/robustness.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import orjson

from kinfuse.errors import FormatError
from kinfuse.geometry import is_rigid
from kinfuse.io.base import read_json
from kinfuse.io.output import Output
from kinfuse.io.values import as_array

VERSION = 1
MAX_TRANSLATION_MM = 1e8  # sensors of one rig are metres apart; beyond this, world mm overflow
# A room-scale rig is a few sensors (9 Azure Kinects per sync chain); 100 leaves room for
# several chains and keeps every per-pair step (inspect's table, the self-checks) small.
MAX_SENSORS = 100
UNITS_TO_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}


@dataclass
class Extrinsics:
    """sensor id -> sensor_to_world (4x4, mm); `world` describes the frame; `diagnostics` per sensor."""

    sensor_to_world: dict[str, np.ndarray]
    world: dict = field(default_factory=lambda: {"frame": "sensor", "units": "mm"})
    diagnostics: dict[str, dict] = field(default_factory=dict)

    def pose(self, sensor: str) -> np.ndarray:
        return self.sensor_to_world[sensor]

    @property
    def sensors(self) -> list[str]:
        return list(self.sensor_to_world)


def read_extrinsics(path) -> Extrinsics:
    path = str(path)
    doc = read_json(path, what="extrinsics file")
    if not isinstance(doc, dict) or doc.get("kinfuse") != "extrinsics":
        raise FormatError(path, None, 'expected {"kinfuse": "extrinsics", ...}')
    if doc.get("version") != VERSION:
        raise FormatError(path, None, f"unsupported extrinsics version {doc.get('version')!r}")
    sensors = doc.get("sensors")
    if not isinstance(sensors, dict) or not sensors:
        raise FormatError(path, "sensors", "expected an object of sensors")
    if len(sensors) > MAX_SENSORS:
        raise FormatError(path, "sensors", f"{len(sensors)} sensors: more than the {MAX_SENSORS} "
                          "a rig can have (docs/robustness.md)")
    world, scale = _world(path, doc.get("world", {}))
    poses, diagnostics = {}, {}
    for sensor, entry in sensors.items():
        where = f"sensors.{sensor}.sensor_to_world"
        if not isinstance(entry, dict):
            raise FormatError(path, f"sensors.{sensor}", "expected an object with sensor_to_world")
        T = as_array(entry.get("sensor_to_world"), (4, 4), path, where, "sensor_to_world")
        if not np.all(np.isfinite(T)):
            raise FormatError(path, where, "matrix has NaN or infinite values")
        if not is_rigid(T):
            raise FormatError(path, where, "not a rigid transform (rotation must be orthonormal, det +1)")
        if not np.abs(T[:3, 3]).max() * scale <= MAX_TRANSLATION_MM:  # (scale <= 1000: no overflow)
            raise FormatError(path, where, f"translation {np.abs(T[:3, 3]).max() * scale:g} mm is "
                              f"beyond {MAX_TRANSLATION_MM:g} mm (100 km): not a room")
        if scale != 1.0:
            T = T.copy()
            T[:3, 3] *= scale
        poses[sensor] = T
        diagnostics[sensor] = {k: v for k, v in entry.items() if k != "sensor_to_world"}
    return Extrinsics(poses, world, diagnostics)


def _world(path: str, world) -> tuple[dict, float]:
    """The world description, with its translations' unit as a factor to mm."""
    if not isinstance(world, dict):
        raise FormatError(path, "world", "expected an object (frame, units, up)")
    if "units" not in world:
        return world, 1.0
    units = world["units"]
    if not isinstance(units, str) or units not in UNITS_TO_MM:
        shown = repr(units) if not isinstance(units, str) else repr(units[:20])
        raise FormatError(path, "world.units", f"unknown units {shown}: expected \"mm\", \"cm\" "
                          "or \"m\" (the unit of the sensor_to_world translations)")
    return dict(world, units="mm"), UNITS_TO_MM[units]


def write_extrinsics(path, extrinsics: Extrinsics) -> None:
    for sensor, T in extrinsics.sensor_to_world.items():
        if not is_rigid(T):
            raise ValueError(f"sensor {sensor}: pose is not a rigid transform")
    doc = {
        "kinfuse": "extrinsics",
        "version": VERSION,
        "world": extrinsics.world,
        "sensors": {
            s: {"sensor_to_world": np.round(T, 6).tolist(), **extrinsics.diagnostics.get(s, {})}
            for s, T in extrinsics.sensor_to_world.items()
        },
    }
    with Output(path) as f:
        f.write(orjson.dumps(doc, option=orjson.OPT_INDENT_2 | orjson.OPT_SERIALIZE_NUMPY))
        f.write(b"\n")
