"""The surfaces file: displays and other flat rectangles in the extrinsics' world frame.

```
{"kinfuse": "surfaces", "version": 1, "units": "mm", "frame": "world",
 "surfaces": {"wall": {"corners": [[x, y, z] top-left, top-right, bottom-right, bottom-left],
                       "pixels": [3840, 2160]}, ...}}
```
Pixel (0, 0) is the top-left corner, u runs toward top-right, v toward bottom-left. No up axis
is assumed: the corners say where the surface is and which way it faces (its front is the side
from which the corners read top-left, top-right, bottom-right, bottom-left, clockwise).

A surface must be planar and rectangular: every corner within TOLERANCE_MM (or
TOLERANCE_FRACTION of the diagonal, whichever is larger) of the rectangle fitted to the four:
a tape-measured display is a few mm off; a centimetre on a 2 m wall is still a rectangle, a
corner 5 cm off is a typing error.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass

import numpy as np

from kinfuse.errors import FormatError, UsageError
from kinfuse.io.base import read_bounded
from kinfuse.io.output import Output

VERSION = 1
MAX_BYTES = 1 << 20  # a thousand surfaces are ~200 kB; more is not a surfaces file
TOLERANCE_MM = 15.0
TOLERANCE_FRACTION = 0.01
MIN_SIDE_MM = 10.0
COORD_LIMIT_MM = 1e8  # as the extrinsics' translations


@dataclass(frozen=True)
class Surface:
    """A rectangle: top-left corner, unit axes u (to top-right) and v (to bottom-left), size.

    normal points to the front (toward people who read it: u x v's opposite, see module doc)."""

    id: str
    origin_mm: np.ndarray  # (3,) top-left
    u: np.ndarray  # (3,) unit, toward top-right
    v: np.ndarray  # (3,) unit, toward bottom-left, orthogonal to u
    width_mm: float
    height_mm: float
    pixels: tuple[float, float]
    corners_mm: np.ndarray  # (4, 3) as given

    @property
    def normal(self) -> np.ndarray:
        return np.cross(self.v, self.u)

    @property
    def px_per_mm(self) -> np.ndarray:
        return np.array([self.pixels[0] / self.width_mm, self.pixels[1] / self.height_mm])

    def rectangle(self) -> np.ndarray:
        """(4, 3) the fitted rectangle's corners TL, TR, BR, BL."""
        o, U, V = self.origin_mm, self.u * self.width_mm, self.v * self.height_mm
        return np.array([o, o + U, o + U + V, o + V])

    def as_json(self) -> dict:
        return {"corners": np.round(self.corners_mm, 3).tolist(),
                "pixels": [_num(p) for p in self.pixels]}


def _num(x: float):
    return int(x) if float(x).is_integer() else float(x)


def fit_rectangle(sid: str, corners, pixels, where: str = "") -> Surface:
    """A Surface from four corners TL, TR, BR, BL (mm), checked: planar and rectangular within
    the tolerance, not degenerate. Raises ValueError with the defect (the caller names the
    file)."""
    c = np.asarray(corners, float)
    if c.shape != (4, 3):
        raise ValueError("corners must be 4 points [x, y, z] (top-left, top-right, "
                         "bottom-right, bottom-left)")
    if not np.isfinite(c).all():
        raise ValueError("a corner is NaN or infinite")
    if np.abs(c).max() > COORD_LIMIT_MM:
        raise ValueError(f"a corner is beyond {COORD_LIMIT_MM:g} mm")
    tl, tr, br, bl = c
    u_vec = ((tr - tl) + (br - bl)) / 2  # mean top and bottom edges
    v_vec = ((bl - tl) + (br - tr)) / 2  # mean left and right edges
    width, height = float(np.linalg.norm(u_vec)), float(np.linalg.norm(v_vec))
    if min(width, height) < MIN_SIDE_MM:
        raise ValueError(f"degenerate: a side is shorter than {MIN_SIDE_MM:g} mm "
                         f"({width:.1f} x {height:.1f} mm)")
    u = u_vec / width
    v = v_vec - (v_vec @ u) * u
    vn = float(np.linalg.norm(v))
    if vn < MIN_SIDE_MM:
        raise ValueError("degenerate: the corners lie on one line")
    v /= vn
    center = c.mean(axis=0)
    height = float(v_vec @ v)
    origin = center - u * width / 2 - v * height / 2
    fitted = np.array([origin, origin + u * width, origin + u * width + v * height,
                       origin + v * height])
    off = np.linalg.norm(c - fitted, axis=1)
    tol = max(TOLERANCE_MM, TOLERANCE_FRACTION * math.hypot(width, height))
    worst = int(np.argmax(off))
    if off[worst] > tol:
        normal = np.cross(v, u)
        out_of_plane = abs(float((c[worst] - center) @ normal))
        names = ("top-left", "top-right", "bottom-right", "bottom-left")
        kind = "not planar" if out_of_plane > tol else "not rectangular"
        raise ValueError(f"{kind}: the {names[worst]} corner is {off[worst]:.0f} mm from the "
                         f"fitted rectangle ({out_of_plane:.0f} mm out of its plane; tolerance "
                         f"{tol:.0f} mm); check the corner order TL, TR, BR, BL")
    p = pixels
    if (not isinstance(p, (list, tuple)) or len(p) != 2
            or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in p)):
        raise ValueError("pixels must be [width, height], two positive numbers")
    if not all(math.isfinite(x) and x > 0 for x in p):
        raise ValueError(f"pixels must be positive, got {list(p)}")
    return Surface(sid, origin, u, v, width, height, (float(p[0]), float(p[1])), c)


def _no_duplicates(pairs):
    seen = {}
    for k, v in pairs:
        if k in seen:
            raise _Duplicate(k)
        seen[k] = v
    return seen


class _Duplicate(Exception):
    pass


def _reject_constant(name):
    raise ValueError(f"{name} is not a number JSON allows")


def read_surfaces(path) -> dict[str, Surface]:
    """Every surface of a surfaces file, checked; one-line FormatError naming the file, the
    surface and the defect."""
    path = os.fspath(path)
    data = read_bounded(path, MAX_BYTES, "surfaces file")
    try:
        doc = json.loads(data, object_pairs_hook=_no_duplicates, parse_constant=_reject_constant)
    except _Duplicate as d:
        raise FormatError(path, None, f"key {d.args[0]!r} appears twice (duplicate surface id "
                          "or field)") from None
    except (ValueError, UnicodeDecodeError) as e:
        raise FormatError(path, None, f"not JSON ({str(e).splitlines()[0]})") from None
    return surfaces_from_doc(doc, path)


def surfaces_from_doc(doc, path="surfaces") -> dict[str, Surface]:
    if not isinstance(doc, dict) or doc.get("kinfuse") != "surfaces":
        raise FormatError(path, None, 'expected {"kinfuse": "surfaces", "version": 1, ...}')
    if doc.get("version") != VERSION:
        raise FormatError(path, None, f"unsupported surfaces version {doc.get('version')!r}")
    if doc.get("units", "mm") != "mm":
        raise FormatError(path, None, f"units must be mm, got {doc.get('units')!r}")
    if doc.get("frame", "world") != "world":
        raise FormatError(path, None, f"frame must be world, got {doc.get('frame')!r} (fit a "
                          "sensor-frame measurement with `kinfuse surfaces fit --corners`)")
    entries = doc.get("surfaces")
    if not isinstance(entries, dict) or not entries:
        raise FormatError(path, None, "surfaces must be an object of one or more surfaces")
    out = {}
    for sid, s in entries.items():
        where = f"surface {sid!r}"
        if not sid or not isinstance(s, dict):
            raise FormatError(path, where, "must be an object with corners and pixels")
        for key in ("corners", "pixels"):
            if key not in s:
                raise FormatError(path, where, f"needs {key}")
        corners = s["corners"]
        if (not isinstance(corners, list) or len(corners) != 4 or not all(
                isinstance(p, list) and len(p) == 3 for p in corners)):
            raise FormatError(path, where, "corners must be 4 points [x, y, z] (top-left, "
                              "top-right, bottom-right, bottom-left)")
        if any(v is None for p in corners for v in p):
            raise FormatError(path, where, "a corner is NaN (null)")
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                   for p in corners for v in p):
            raise FormatError(path, where, "corners must be numbers")
        try:
            out[sid] = fit_rectangle(sid, corners, s["pixels"])
        except ValueError as e:
            raise FormatError(path, where, str(e)) from None
    return out


def surfaces_doc(surfaces: dict[str, Surface], pointing_offset=None) -> dict:
    doc = {"kinfuse": "surfaces", "version": VERSION, "units": "mm", "frame": "world",
           "surfaces": {sid: s.as_json() for sid, s in surfaces.items()}}
    if pointing_offset is not None:  # kinfuse.surfaces.offset, optional
        doc["pointing_offset_deg"] = {"pitch": round(pointing_offset[0], 3),
                                      "yaw": round(pointing_offset[1], 3)}
    return doc


def write_surfaces(path, surfaces: dict[str, Surface], pointing_offset=None) -> None:
    """The surfaces file, atomically (kinfuse.io.output); pointing_offset (pitch, yaw) degrees,
    optional (kinfuse.surfaces.offset)."""
    if not surfaces:
        raise UsageError("no surfaces to write")
    with Output(path) as f:
        f.write(json.dumps(surfaces_doc(surfaces, pointing_offset), indent=1).encode() + b"\n")


def read_pointing_offset(path) -> tuple[float, float] | None:
    """The optional "pointing_offset_deg": {"pitch": P, "yaw": Y} of a surfaces file (checked:
    numbers within 20 degrees), or None."""
    path = os.fspath(path)
    with open(path, "rb") as f:
        doc = json.loads(f.read(MAX_BYTES + 1))
    off = doc.get("pointing_offset_deg") if isinstance(doc, dict) else None
    if off is None:
        return None
    try:
        p, y = float(off["pitch"]), float(off["yaw"])
    except (TypeError, KeyError, ValueError):
        raise FormatError(path, "pointing_offset_deg", "must be {pitch: DEG, yaw: DEG}") from None
    if not (abs(p) <= 20 and abs(y) <= 20):
        raise FormatError(path, "pointing_offset_deg", "pitch and yaw must be within 20 degrees")
    return p, y


def check_against_sensors(surfaces: dict[str, Surface], sensor_to_world: dict) -> None:
    """UsageError for a surface whose back faces every sensor: people in front of it are
    then out of every sensor's sight (the wall is in between), so its corners are in the wrong
    order (mirrored) or in another world than the extrinsics."""
    if not sensor_to_world:
        return
    pos = np.array([np.asarray(T, float)[:3, 3] for T in sensor_to_world.values()])
    for sid, s in surfaces.items():
        ahead = (pos - s.origin_mm) @ s.normal
        if (ahead < 0).all():
            raise UsageError(f"surface {sid!r}: every sensor is behind it (its back faces "
                             "them): corners mirrored (give TL, TR, BR, BL as seen from the "
                             "room) or in another world than the extrinsics")
