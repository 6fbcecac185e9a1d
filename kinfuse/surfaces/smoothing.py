"""Cursor smoothing: the 1-euro filter (Casiez, Roussel & Vogel, CHI 2012), causal, for live
output; and the look-ahead mean that file output may use instead.

The 1-euro filter is a first-order low-pass whose cutoff rises with the signal's speed: a held
hand is smoothed hard (the jitter a still pointer must not show), a moving one barely (the lag
a moving cursor must not show). It needs no look-ahead: the estimate at a frame depends on that
frame and the ones before it only.
"""

from __future__ import annotations

import math

import numpy as np


def _alpha(cutoff_hz, dt_s: float):
    tau = 1.0 / (2.0 * math.pi * cutoff_hz)
    return 1.0 / (1.0 + tau / dt_s)


class OneEuro:
    """1-euro filter over (K, 3) points (K joints or estimates filtered together; each point's
    speed sets its own cutoff). min_cutoff_hz: cutoff when still; beta: cutoff gain per mm/s;
    d_cutoff_hz: cutoff of the speed estimate."""

    def __init__(self, min_cutoff_hz: float = 0.5, beta: float = 0.01, d_cutoff_hz: float = 1.0):
        self.min_cutoff = min_cutoff_hz
        self.beta = beta
        self.d_cutoff = d_cutoff_hz
        self.x = None
        self.dx = None
        self.t_usec = None

    def __call__(self, t_usec: int, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, float)
        if self.x is None or self.x.shape != x.shape or t_usec <= self.t_usec:
            self.x, self.dx, self.t_usec = x.copy(), np.zeros_like(x), t_usec
            return self.x.copy()
        dt = (t_usec - self.t_usec) * 1e-6
        self.t_usec = t_usec
        finite = np.isfinite(x).all()
        if not finite or not np.isfinite(self.x).all():
            return self._gaps(dt, x)
        step = x - self.x
        self.dx += _alpha(self.d_cutoff, dt) * (step / dt - self.dx)
        speed = np.sqrt(np.einsum("...k,...k->...", self.dx, self.dx))[..., None]
        # alpha = 1 / (1 + tau / dt), tau = 1 / (2 pi cutoff)
        a = 1.0 / (1.0 + 1.0 / (2.0 * math.pi * dt * (self.min_cutoff + self.beta * speed)))
        self.x += a * step
        return self.x.copy()

    def _gaps(self, dt: float, x: np.ndarray) -> np.ndarray:
        """A step with missing points: a point that was missing restarts from its new value,
        a point missing now holds its last estimate."""
        fresh = ~np.isfinite(self.x) & np.isfinite(x)
        self.x[fresh] = x[fresh]
        self.dx[fresh] = 0.0
        dx = np.nan_to_num((x - self.x) / dt)
        self.dx = self.dx + _alpha(self.d_cutoff, dt) * (dx - self.dx)
        speed = np.linalg.norm(self.dx, axis=-1, keepdims=True)
        a = _alpha(self.min_cutoff + self.beta * speed, dt)
        out = self.x + a * (x - self.x)
        self.x = np.where(np.isfinite(x), out, self.x)
        return self.x.copy()
