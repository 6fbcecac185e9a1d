"""One instant's bodies from every sensor in the world frame, as flat arrays."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kinfuse.geometry import matrix_to_quat
from kinfuse.skeleton import BodyFrame


@dataclass
class Observations:
    """N bodies of all sensors at one instant: sensor (N,) index, body_id (N,),
    positions_mm (N, J, 3) world, quat_wxyz (N, J, 4) world, confidence (N, J),
    relabelled (N,) set when flip repair swapped a body's left and right."""

    sensor: np.ndarray
    body_id: np.ndarray
    positions_mm: np.ndarray
    quat_wxyz: np.ndarray
    confidence: np.ndarray
    relabelled: np.ndarray

    @property
    def n(self) -> int:
        return len(self.sensor)

    @classmethod
    def empty(cls, n_joints: int) -> Observations:
        return cls(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, n_joints, 3)),
                   np.zeros((0, n_joints, 4)), np.zeros((0, n_joints), np.uint8),
                   np.zeros(0, bool))

    @classmethod
    def concatenate(cls, parts: list[tuple[int, BodyFrame]], n_joints: int) -> Observations:
        """Join (sensor index, BodyFrame already in world) pairs into one Observations."""
        parts = [(i, f) for i, f in parts if f.n_bodies]
        if not parts:
            return cls.empty(n_joints)
        if len(parts) == 1:
            i, f = parts[0]
            return cls(np.full(f.n_bodies, i), f.ids, f.positions_mm, f.quat_wxyz,
                       f.confidence, np.zeros(f.n_bodies, bool))
        n = sum(f.n_bodies for _, f in parts)
        return cls(
            np.concatenate([np.full(f.n_bodies, i) for i, f in parts]),
            np.concatenate([f.ids for _, f in parts]),
            np.concatenate([f.positions_mm for _, f in parts]),
            np.concatenate([f.quat_wxyz for _, f in parts]),
            np.concatenate([f.confidence for _, f in parts]),
            np.zeros(n, bool),
        )


class SensorPose:
    """A sensor_to_world transform ready to apply to positions and joint orientations."""

    def __init__(self, sensor_to_world: np.ndarray):
        self.matrix = np.asarray(sensor_to_world, dtype=float)
        self.R_T = self.matrix[:3, :3].T.copy()
        self.t = self.matrix[:3, 3].copy()
        w, x, y, z = matrix_to_quat(self.matrix[:3, :3])
        # q_world = q_sensor_to_world * q_joint, as one matrix product on the right.
        self.left_T = np.array([[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]]).T

    def positions(self, pos_mm: np.ndarray) -> np.ndarray:
        return pos_mm @ self.R_T + self.t

    def orientations(self, quat_wxyz: np.ndarray) -> np.ndarray:
        return quat_wxyz @ self.left_T


class Group:
    """The observations a matcher put together as one person in this frame.

    `person` is the matcher's handle (a track, a label); `id` the output id (None while the
    person is not confirmed); `output` whether the frame reports it.
    """

    __slots__ = ("person", "members", "id", "output")

    def __init__(self, person, members: list[int], id: int | None = None, output: bool = True):
        self.person = person
        self.members = members
        self.id = id
        self.output = output


def member_matrix(groups: list[Group]) -> np.ndarray:
    """(P, S) observation indices of each group, padded with -1 on the right."""
    width = max((len(g.members) for g in groups), default=0)
    M = np.full((len(groups), max(width, 1)), -1, np.int64)
    for i, g in enumerate(groups):
        M[i, : len(g.members)] = g.members
    return M
