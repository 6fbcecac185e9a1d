"""Which way is up in the world frame: from the extrinsics when they know the floor, otherwise
estimated from the people.

Calibration with a floor (or manual poses) writes `"up": "+z"` into the extrinsics' world; a
sensor-frame world (`--world sensor`: the reference camera's x right, y down, z forward) has no
up, and nothing may assume one (DESIGN.md). People stand, walk, squat, lunge and turn, but their
spine points up on average: the mean pelvis-to-neck direction of confident bodies is within a few
degrees of gravity after a few dozen bodies, even with squats and lunges in them (the trunk leans
forwards as often as it leans back, and never past horizontal).
"""

from __future__ import annotations

import numpy as np

from kinfuse.skeleton import Confidence, JointSet

_AXES = {"x": 0, "y": 1, "z": 2}


def up_from_world(world: dict | None) -> np.ndarray | None:
    """The unit up vector an extrinsics' world description states ("up": "+z", "z", "-y"...),
    or None when it states none."""
    text = str((world or {}).get("up") or "").strip().lower()
    if not text or text[-1] not in _AXES:
        return None
    sign = -1.0 if text.startswith("-") else 1.0
    up = np.zeros(3)
    up[_AXES[text[-1]]] = sign
    return up


class UpDirection:
    """The world's up: fixed when the extrinsics give it, else the running mean of the people's
    pelvis-to-neck directions (`update` with each instant's bodies until `settle_bodies` were
    seen; before that, the mean so far, or `None` with nobody seen yet)."""

    def __init__(self, joint_set: JointSet, known: np.ndarray | None = None,
                 settle_bodies: int = 300):
        self.known = known is not None
        self._sum = np.zeros(3) if known is None else np.asarray(known, float).copy()
        self.bodies = 0
        self.settle_bodies = settle_bodies
        self.pelvis = joint_set.pelvis_index
        names = joint_set.joint_names
        self.neck = joint_set.index("NECK" if "NECK" in names else "Neck")
        self.vector: np.ndarray | None = None if known is None else self._sum / np.linalg.norm(
            self._sum)

    @property
    def settled(self) -> bool:
        return self.known or self.bodies >= self.settle_bodies

    def update(self, positions_mm: np.ndarray, confidence: np.ndarray) -> None:
        """Take one instant's bodies (N, J, 3) in the world into the estimate."""
        if self.settled or not len(positions_mm):
            return
        ok = ((confidence[:, self.pelvis] >= Confidence.MEDIUM)
              & (confidence[:, self.neck] >= Confidence.MEDIUM))
        if not ok.any():
            return
        spine = positions_mm[ok, self.neck] - positions_mm[ok, self.pelvis]
        n = np.linalg.norm(spine, axis=1, keepdims=True)
        good = n[:, 0] > 1.0
        self._sum += (spine[good] / n[good]).sum(0)
        self.bodies += int(good.sum())
        norm = np.linalg.norm(self._sum)
        if norm > 0:
            self.vector = self._sum / norm
