"""Each sensor's observed jitter, per body and joint: merge weights from what the sensors do.

The paper weighs a joint by its reported confidence alone, which says nothing about how noisy a
sensor is: real two-Kinect recordings (issue 20) had one sensor's wrists jitter more than the
other's at the same MEDIUM confidence (farther away, the body seen edge-on, a worse unit), and an
equal-weight mean of a steady and a noisy sensor jitters more than the steady one alone
(sigma^2 (1 + k^2) / 4 > sigma^2 once the noisier is more than sqrt(3) times as noisy).

`JitterTable` keeps, per (sensor, body_id), its last two reported positions and an exponential
mean over about `window` frames of each joint's squared second difference |x(t) - 2 x(t-1) +
x(t-2)|^2: the sensor's own frame-to-frame noise there, in the world (6 sigma^2 per axis for
white noise). What it relies on:
- a body tracker's noise is its own: two sensors watching the same joint see the same motion,
  so the motion's share of the second difference (a wrist at 4 m/s^2 moves ~4 mm/frame^2 at 30
  Hz, against 15-60 mm/frame^2 of sensor jitter) is common to both and only pulls the weights
  towards equal, never past it;
- a sensor's noise changes slowly (with distance and the angle it sees the body at, over
  seconds as people move), so a mean over ~1.5 s follows it, and weights that change slowly
  do not themselves move the fused joint from frame to frame (a weight step of dw moves it by
  dw times the sensors' disagreement, tens of millimetres);
- a body's first frames, and frames after a gap or a relabelling, say nothing: a joint's
  weight factor is 1 until every member of its group has `mature` samples.
`factors(rows, members)` gives, per group member and joint, 1/(variance + `shrink` x the
members' mean variance), normalised to mean 1 over the group's members; `high(...)` the members'
positions less their exponential mean over `low_frames` frames. The merge weighs only these
recent changes by the factors (kinfuse.fuse.merge): a sensor's jitter says how much of its frame-
to-frame change is noise, not how far off it is (its body and joint biases, tens of mm in k4abt,
are no smaller for the steadier sensor), so where each joint is on average stays the confidence
weights' (measured on the simulator's scenes of issue 10, whose sensors differ in jitter with
distance but not in bias: weighing whole positions by jitter cost 0.05-0.3 mm of MPJPE there).
"""

from __future__ import annotations

import numpy as np

_ONES3 = np.ones(3)


class JitterTable:
    def __init__(self, n_joints: int, window: float = 45.0, mature: int = 15,
                 floor_mm: float = 3.0, clip: float = 9.0, shrink: float = 0.5,
                 low_frames: float = 5.0, capacity: int = 64):
        self.J = n_joints
        self.alpha = 1.0 / window
        self.mature = mature
        self.floor2 = floor_mm * floor_mm  # no sensor is steadier than this (mm, second difference)
        self.clip = clip  # one frame counts at most this many times the current mean
        self.shrink = shrink  # 1/(variance + shrink x the group's mean variance)
        self.low_alpha = 1.0 / low_frames
        self.rows: dict[tuple[int, int], int] = {}
        self.call = 0
        self._alloc(capacity)

    def _alloc(self, n: int):
        J = self.J
        self.prev1 = np.zeros((n, J, 3))
        self.prev2 = np.zeros((n, J, 3))
        self.last1 = np.full(n, -10, np.int64)  # the call each row was last seen at
        self.last2 = np.full(n, -10, np.int64)
        self.flip = np.zeros(n, bool)  # relabelled when last seen
        self.var = np.zeros((n, J))
        self.n = np.zeros(n, np.int64)
        self.low = np.zeros((n, J, 3))  # the positions' exponential mean (low-passed)

    def _grow(self, wanted: int):
        """Room for `wanted` more rows: the rows of bodies not seen for 10 s are dropped (their
        ids are gone: a tracker never reuses one soon), or the arrays doubled."""
        names = ("prev1", "prev2", "last1", "last2", "flip", "var", "n", "low")
        stale = self.last1 < self.call - 300
        keep = {k: r for k, r in self.rows.items() if not stale[r]}
        order = sorted(keep.values())
        size = len(self.last1)
        if len(order) + wanted > size // 2:
            size *= 2
        arrays = {name: getattr(self, name)[order] for name in names}
        self._alloc(size)
        for name, a in arrays.items():
            getattr(self, name)[:len(order)] = a
        new = {r: i for i, r in enumerate(order)}
        self.rows = {k: new[r] for k, r in keep.items()}

    def observe(self, sensor: np.ndarray, body_id: np.ndarray, X: np.ndarray,
                C: np.ndarray, relabelled: np.ndarray) -> np.ndarray:
        """Take one instant's bodies (positions X (N, J, 3), confidences C (N, J), relabelled
        (N,)) in; returns their rows (N,) for `factors`."""
        self.call += 1
        keys = list(zip(sensor.tolist(), body_id.tolist(), strict=True))
        table = self.rows
        new = [k for k in keys if k not in table]
        while len(table) + len(new) > len(self.last1):
            self._grow(len(new))
            table = self.rows
        for k in new:
            table[k] = len(table)  # rows are 0 .. n-1
        rows = np.array([table[k] for k in keys], np.int64)
        if not len(rows):
            return rows
        fl = relabelled.astype(bool)
        # Two frames in a row, labelled alike: a second difference (else it starts again).
        ok = (self.last1.take(rows) == self.call - 1) & (self.last2.take(rows) == self.call - 2)
        ok &= self.flip.take(rows) == fl
        if np.count_nonzero(ok):
            g = rows[ok]
            d2 = X[ok] - 2.0 * self.prev1.take(g, 0) + self.prev2.take(g, 0)
            sq = np.square(d2) @ _ONES3  # (M, J)
            v = self.var.take(g, 0)
            seen = (self.n.take(g) > 0)[:, None]
            sq = np.where(seen, np.minimum(sq, self.clip * np.maximum(v, self.floor2)), sq)
            # The first samples count fully (a running mean) until the window takes over.
            a = np.maximum(self.alpha, 1.0 / (self.n.take(g) + 1.0))[:, None]
            good = C[ok] > 0
            v += np.where(good, a * (sq - v), 0.0)
            self.var[g] = v
            self.n[g] += 1
        changed = self.flip.take(rows) != fl
        # the low-passed positions: from here after a gap or a relabelling
        cont = (self.last1.take(rows) == self.call - 1) & ~changed
        low = self.low.take(rows, 0)
        low += self.low_alpha * (X - low)
        self.low[rows] = np.where(cont[:, None, None], low, X)
        self.prev2[rows] = self.prev1.take(rows, 0)
        self.prev1[rows] = X
        # a relabelled body's earlier positions carry the other labels: start again
        self.last2[rows] = np.where(changed, -10, self.last1.take(rows))
        self.last1[rows] = self.call
        self.flip[rows] = fl
        return rows

    def high(self, rows: np.ndarray, members: np.ndarray, X: np.ndarray) -> np.ndarray:
        """(P, S, J, 3) the members' positions less their low-passed ones: what changed over
        the last few frames (their jitter, and the motion all of them share)."""
        idx = np.where(members >= 0, members, members[:, :1])
        return X.take(idx, 0) - self.low.take(rows.take(idx), 0)

    def factors(self, rows: np.ndarray, members: np.ndarray) -> np.ndarray | None:
        """(P, S, J) weight factors of the group members (indices into the instant's bodies,
        padded with -1) from their observed jitter: 1/variance, mean 1 over each group's
        members per joint; 1 for a group with a member not yet `mature`. None when no group
        has every member mature."""
        valid = members >= 0
        idx = np.where(valid, members, members[:, :1])
        r = rows.take(idx)  # (P, S)
        mature = (self.n.take(r) >= self.mature) | ~valid
        ready = np.logical_and.reduce(mature, 1) & (np.count_nonzero(valid, 1) >= 2)
        if not np.count_nonzero(ready):
            return None
        v = np.maximum(self.var.take(r, 0), self.floor2)  # (P, S, J)
        v *= valid[..., None]
        n = np.count_nonzero(valid, 1)[:, None]
        # Shrunk towards equal by the members' mean: an estimate over ~1.5 s is itself noisy
        # (and the motion's share is in it), so equally steady sensors keep nearly equal weights.
        v += self.shrink * (v.sum(1) / n)[:, None]
        inv = np.where(valid[..., None], 1.0 / v, 0.0)
        f = inv / (inv.sum(1) / n)[:, None]
        return np.where(ready[:, None, None] & valid[..., None], f, 1.0)  # padding: no weight anyway
