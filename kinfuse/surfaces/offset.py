"""The systematic offset of pointing (Mayer et al., CHI 2015): people pointing with the
eye-fingertip ray miss consistently (low, to one side), and a user-independent correction
removes a good part of it. Here the constant term of their correction: the mean pitch and yaw
by which the calibration rays of `surfaces fit --point` miss their targets, stored in
surfaces.json ("pointing_offset_deg") and taken off every pointing ray by `fuse --surfaces`.

Pitch and yaw are taken about the surfaces' own up (the mean of their -v axes: a display's
pixel rows run down it), so no world axis is assumed.
"""

from __future__ import annotations

import numpy as np

from kinfuse.surfaces.model import Surface


def surfaces_up(surfaces: dict[str, Surface]) -> np.ndarray:
    up = -np.mean([s.v for s in surfaces.values()], axis=0)
    return up / np.linalg.norm(up)


def _angles(d: np.ndarray, up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(elevation, azimuth) of unit directions (N, 3) about `up` (azimuth in an arbitrary but
    fixed horizontal frame)."""
    a = np.cross(up, [1.0, 0, 0] if abs(up[0]) < 0.9 else [0, 1.0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(up, a)
    elev = np.arcsin(np.clip(d @ up, -1, 1))
    azim = np.arctan2(d @ b, d @ a)
    return elev, azim


def fit_offset(origins, directions, targets, up) -> tuple[float, float]:
    """(pitch, yaw) in degrees: the mean by which rays (origin, unit direction) miss the
    directions to their targets (the rays' minus the targets')."""
    o, d, x = (np.asarray(v, float) for v in (origins, directions, targets))
    e = x - o
    e /= np.linalg.norm(e, axis=1, keepdims=True)
    ed, ad = _angles(d, up)
    et, at = _angles(e, up)
    dyaw = (ad - at + np.pi) % (2 * np.pi) - np.pi
    return float(np.degrees(np.mean(ed - et))), float(np.degrees(np.mean(dyaw)))


def correct(directions: np.ndarray, up: np.ndarray, pitch_deg: float, yaw_deg: float
            ) -> np.ndarray:
    """Unit directions (..., 3) with the offset taken off: elevation - pitch, azimuth - yaw."""
    shape = directions.shape
    d = directions.reshape(-1, 3)
    ok = np.isfinite(d).all(axis=1)
    out = np.full_like(d, np.nan)
    if ok.any():
        elev, azim = _angles(d[ok], up)
        elev, azim = elev - np.radians(pitch_deg), azim - np.radians(yaw_deg)
        a = np.cross(up, [1.0, 0, 0] if abs(up[0]) < 0.9 else [0, 1.0, 0])
        a /= np.linalg.norm(a)
        b = np.cross(up, a)
        out[ok] = (np.cos(elev)[:, None] * (np.cos(azim)[:, None] * a + np.sin(azim)[:, None] * b)
                   + np.sin(elev)[:, None] * up)
    return out.reshape(shape)
