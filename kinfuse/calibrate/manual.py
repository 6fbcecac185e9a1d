"""`--method manual`: measured poses (JSON or YAML) validated into the extrinsics format.

    sensors:
      k0: {position_mm: [0, 0, 1500], yaw_deg: 0, pitch_deg: -10, roll_deg: 0}
      k1: {sensor_to_world: [[...], [...], [...], [0, 0, 0, 1]]}   # or a 4x4, translation mm

World frame of the measurements: z up. A sensor with yaw = pitch = roll = 0 looks along +x,
level, image right toward -y. yaw turns the view toward +y (counter-clockwise seen from above),
pitch > 0 looks up, roll > 0 tilts the image's right side down. Applied as
R = Rz(yaw) Ry(-pitch) Rx(roll) R0.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from kinfuse.calibrate.result import CalibrationResult
from kinfuse.errors import FormatError, UsageError
from kinfuse.geometry import is_rigid, make_transform
from kinfuse.io.base import read_bounded
from kinfuse.io.extrinsics import MAX_SENSORS, Extrinsics

# camera axes (x right, y down, z forward) -> the level world pose looking along +x
R0 = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
ANGLE_KEYS = ("yaw_deg", "pitch_deg", "roll_deg")
KNOWN_KEYS = {"position_mm", "sensor_to_world", *ANGLE_KEYS, "serial", "note"}
# A poses file is typed by hand: a few lines per sensor. YAML is parsed in Python at about
# 1 MB/s, so the limit also bounds the time a wrong file (a recording, /dev/zero) takes.
MAX_POSES_BYTES = 1 << 20


def _rot(axis: int, deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def pose_from_angles(position_mm, yaw_deg=0.0, pitch_deg=0.0, roll_deg=0.0) -> np.ndarray:
    """sensor_to_world from a measured position and yaw/pitch/roll (see the module docstring)."""
    R = _rot(2, yaw_deg) @ _rot(1, -pitch_deg) @ _rot(0, roll_deg) @ R0
    return make_transform(R, np.asarray(position_mm, dtype=float))


def _number(path, where, v) -> float:
    # abs() <= also refuses NaN, infinity and integers too large for a float
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not abs(v) <= 1e9:
        raise FormatError(path, where, f"expected a number from -1e9 to 1e9, got {str(v)[:40]}")
    return float(v)


def _matrix(path, where, rows) -> np.ndarray:
    """A 4x4 of numbers, its shape checked before numpy sees it: a YAML alias can make a nested
    list that is small on disk and enormous to walk."""
    if not (isinstance(rows, list) and len(rows) == 4
            and all(isinstance(r, list) and len(r) == 4 for r in rows)):
        raise FormatError(path, where, "expected a 4x4 matrix")
    return np.array([[_number(path, where, v) for v in r] for r in rows])


def read_poses(path) -> dict[str, np.ndarray]:
    """Read a measured-poses file; every problem is a FormatError naming the key."""
    path = str(path)
    try:
        text = read_bounded(path, MAX_POSES_BYTES, "measured-poses file").decode("utf-8")
    except UnicodeDecodeError as e:
        raise FormatError(path, f"byte {e.start}", "not UTF-8 text") from None
    try:
        if path.lower().endswith((".yaml", ".yml")):
            import yaml

            doc = yaml.safe_load(text)
        else:
            import json

            doc = json.loads(text)
    except Exception as e:  # yaml and json raise different types; both mean "not parseable"
        raise FormatError(path, None, f"not valid JSON/YAML ({type(e).__name__}: {e})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("sensors"), dict) or not doc["sensors"]:
        raise FormatError(path, "sensors", "expected a mapping of sensor id -> pose")
    if len(doc["sensors"]) > MAX_SENSORS:
        raise FormatError(path, "sensors", f"{len(doc['sensors'])} sensors: more than the "
                          f"{MAX_SENSORS} a rig can have (docs/robustness.md)")
    poses = {}
    for sensor, entry in doc["sensors"].items():
        where = f"sensors.{sensor}"
        if not isinstance(entry, dict):
            raise FormatError(path, where, "expected a mapping with position_mm and angles, or "
                                           "sensor_to_world")
        unknown = set(entry) - KNOWN_KEYS
        if unknown:
            raise FormatError(path, f"{where}.{sorted(unknown)[0]}",
                              f"unknown key (known: {', '.join(sorted(KNOWN_KEYS))})")
        if "sensor_to_world" in entry:
            T = _matrix(path, f"{where}.sensor_to_world", entry["sensor_to_world"])
            if not is_rigid(T):
                raise FormatError(path, f"{where}.sensor_to_world",
                                  "expected a rigid 4x4 (orthonormal rotation, det +1, last row "
                                  "0 0 0 1, translation in mm)")
        else:
            pos = entry.get("position_mm")
            if not isinstance(pos, (list, tuple)) or len(pos) != 3:
                raise FormatError(path, f"{where}.position_mm", "expected [x, y, z] in mm")
            xyz = [_number(path, f"{where}.position_mm[{i}]", v) for i, v in enumerate(pos)]
            angles = [_number(path, f"{where}.{k}", entry.get(k, 0.0)) for k in ANGLE_KEYS]
            T = pose_from_angles(xyz, *angles)
        poses[str(sensor)] = T
    return poses


MIN_APART_MM = 50.0  # two sensors cannot hang closer than their own housings (103 x 39 mm)
MAX_APART_MM = 100_000.0  # no room-scale rig spans 100 m: the numbers are not millimetres


def check_poses(path, poses: dict[str, np.ndarray]) -> None:
    """The self-check of measured poses: a rig whose sensors share a spot (a copied entry, or
    metres typed for millimetres) or span more than a building is refused, naming the keys."""
    names = list(poses)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            d = float(np.linalg.norm(poses[a][:3, 3] - poses[b][:3, 3]))
            if d < MIN_APART_MM:
                raise FormatError(path, f"sensors.{b}", f"is {d:.0f} mm from sensors.{a}: two "
                                  "sensors cannot share a spot (a copied entry? positions are "
                                  "in mm, not metres)")
            if d > MAX_APART_MM:
                raise FormatError(path, f"sensors.{b}", f"is {d / 1000:.0f} m from sensors.{a}: "
                                  "positions are in mm")


def calibrate_manual(inputs, reference=None):

    items = [inputs] if isinstance(inputs, (str, Path)) else list(inputs)
    if len(items) != 1:
        raise UsageError("--method manual takes one poses file (JSON or YAML)")
    poses = read_poses(items[0])
    check_poses(items[0], poses)
    reference = reference or next(iter(poses))
    if reference not in poses:
        raise UsageError(f"reference sensor {reference!r} is not in {items[0]}")
    diagnostics = {s: {"method": "manual", "source": str(items[0])} for s in poses}
    world = {"frame": "manual", "reference": reference, "units": "mm", "up": "+z"}
    return CalibrationResult(Extrinsics(poses, world, diagnostics), reference, "manual")
