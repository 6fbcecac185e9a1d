"""Rays against the surfaces, as arrays: R rays x S surfaces in one call."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kinfuse.surfaces.model import Surface


@dataclass(frozen=True)
class Planes:
    """S surfaces stacked: origins, axes, normals (S, 3), sizes (S, 2) mm, px per mm (S, 2)."""

    ids: tuple[str, ...]
    origin: np.ndarray
    u: np.ndarray
    v: np.ndarray
    normal: np.ndarray
    size_mm: np.ndarray
    px_per_mm: np.ndarray

    @classmethod
    def of(cls, surfaces: dict[str, Surface]) -> Planes:
        s = list(surfaces.values())

        def rows(values, k):  # (S, k), also for no surfaces (fitting from pointing alone)
            return np.array(values, float).reshape(len(s), k)

        return cls(tuple(surfaces), rows([x.origin_mm for x in s], 3), rows([x.u for x in s], 3),
                   rows([x.v for x in s], 3), rows([x.normal for x in s], 3),
                   rows([[x.width_mm, x.height_mm] for x in s], 2),
                   rows([x.px_per_mm for x in s], 2))

    def __len__(self) -> int:
        return len(self.ids)

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """(..., S) signed distance of points (..., 3) to each plane (+ in front)."""
        return np.einsum("...sk,sk->...s", points[..., None, :] - self.origin, self.normal)

    def plane_mm(self, points: np.ndarray) -> np.ndarray:
        """(..., S, 2) in-plane coordinates (mm from the top-left, along u and v)."""
        d = points[..., None, :] - self.origin
        return np.stack([np.einsum("...sk,sk->...s", d, self.u),
                         np.einsum("...sk,sk->...s", d, self.v)], axis=-1)

    def inside(self, mm: np.ndarray, margin_mm: float = 0.0) -> np.ndarray:
        """(..., S) whether in-plane points (..., S, 2) lie on the rectangle (+ margin)."""
        return ((mm >= -margin_mm) & (mm <= self.size_mm + margin_mm)).all(axis=-1)

    def cast(self, origin: np.ndarray, direction: np.ndarray):
        """Rays (R, 3) origin + t direction (t > 0) against every surface: per ray the nearest
        surface hit inside its rectangle: index (R,) (-1: none), mm (R, 2), t (R,) mm along a
        unit direction (NaN: none), all (R, S, 2) in-plane points and (R, S) hit flags."""
        if not len(self):
            R = len(origin)
            return (np.full(R, -1), np.zeros((R, 2)), np.full(R, np.nan), np.zeros((R, 0, 2)),
                    np.zeros((R, 0), bool))
        denom = direction @ self.normal.T  # (R, S)
        num = np.einsum("sk,sk->s", self.origin, self.normal)[None, :] - origin @ self.normal.T
        with np.errstate(divide="ignore", invalid="ignore"):
            t = num / denom
        ok = np.isfinite(t) & (t > 0)
        points = origin[:, None, :] + np.where(ok, t, 0.0)[..., None] * direction[:, None, :]
        d = points - self.origin
        mm = np.stack([np.einsum("rsk,sk->rs", d, self.u), np.einsum("rsk,sk->rs", d, self.v)],
                      axis=-1)
        hit = ok & self.inside(mm)
        tt = np.where(hit, t, np.inf)
        best = np.argmin(tt, axis=1) if len(self) else np.zeros(len(origin), int)
        r = np.arange(len(origin))
        any_hit = hit[r, best] if len(self) else np.zeros(len(origin), bool)
        index = np.where(any_hit, best, -1)
        return index, mm[r, best], np.where(any_hit, tt[r, best], np.nan), mm, hit

    def to_px(self, index: np.ndarray, mm: np.ndarray) -> np.ndarray:
        """(R, 2) pixels of in-plane points (R, 2) on surfaces `index` (R,) (>= 0)."""
        return mm * self.px_per_mm[index]
