"""Extrinsics JSON: every sensor's pose in one world frame (4x4 row-major, translation in mm)."""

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
    doc = read_json(path)
    if not isinstance(doc, dict) or doc.get("kinfuse") != "extrinsics":
        raise FormatError(path, None, 'expected {"kinfuse": "extrinsics", ...}')
    if doc.get("version") != VERSION:
        raise FormatError(path, None, f"unsupported extrinsics version {doc.get('version')!r}")
    sensors = doc.get("sensors")
    if not isinstance(sensors, dict) or not sensors:
        raise FormatError(path, "sensors", "expected an object of sensors")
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
        if not np.abs(T[:3, 3]).max() <= MAX_TRANSLATION_MM:
            raise FormatError(path, where, f"translation {np.abs(T[:3, 3]).max():g} mm is beyond "
                              f"{MAX_TRANSLATION_MM:g} mm (100 km): not a room")
        poses[sensor] = T
        diagnostics[sensor] = {k: v for k, v in entry.items() if k != "sensor_to_world"}
    return Extrinsics(poses, doc.get("world", {}), diagnostics)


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
