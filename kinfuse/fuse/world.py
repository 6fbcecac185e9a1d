"""One instant's bodies from every sensor in the world frame, as flat arrays."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kinfuse.geometry import matrix_to_quat


@dataclass
class Observations:
    """N bodies of all sensors at one instant: sensor (N,) index, body_id (N,),
    positions_mm (N, J, 3) world, quat_wxyz (N, J, 4) world, confidence (N, J),
    relabelled (N,) set when flip repair swapped a body's left and right.

    face_cos, right (N,): the bodies' side evidence as reported (the tracked matcher's: the
    face against the torso, kinfuse.fuse.sides; whether the label segment began facing away
    from the sensor, kinfuse.fuse.segments), once the matcher has worked it out; None before
    that, and once flip repair relabels any body."""

    sensor: np.ndarray
    body_id: np.ndarray
    positions_mm: np.ndarray
    quat_wxyz: np.ndarray
    confidence: np.ndarray
    relabelled: np.ndarray
    face_cos: np.ndarray | None = None
    right: np.ndarray | None = None

    @property
    def n(self) -> int:
        return len(self.sensor)

    @classmethod
    def empty(cls, n_joints: int) -> Observations:
        return cls(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, n_joints, 3)),
                   np.zeros((0, n_joints, 4)), np.zeros((0, n_joints), np.uint8),
                   np.zeros(0, bool))


class RigPoses:
    """Every sensor's sensor_to_world, stacked: one instant's bodies of all sensors go to the
    world in two batched matrix products (`stacked_to_world`)."""

    def __init__(self, sensor_to_world: list[np.ndarray]):
        M = np.stack([np.asarray(T, dtype=float) for T in sensor_to_world])
        self.matrices = M
        self.R = np.ascontiguousarray(M[:, :3, :3])  # (S, 3, 3)
        self.t = np.ascontiguousarray(M[:, :3, 3])  # (S, 3)
        w, x, y, z = np.moveaxis(matrix_to_quat(M[:, :3, :3]), -1, 0)
        # q_world = q_sensor_to_world * q_joint, as a matrix product on the left.
        L = np.stack(
            [np.stack([w, -x, -y, -z], -1), np.stack([x, w, -z, y], -1),
             np.stack([y, z, w, -x], -1), np.stack([z, -y, x, w], -1)], axis=1)  # (S, 4, 4)
        # Transposed once, so that a body's rows multiply on the right: x R^T + t, q L^T.
        self.RT = np.ascontiguousarray(self.R.transpose(0, 2, 1))
        self.LT = np.ascontiguousarray(L.transpose(0, 2, 1))
        self._labels = np.zeros((len(M), 0), np.int64)

    def labels(self, k: int, n: int) -> np.ndarray:
        """(n,) sensor index k, a read-only view (one instant's labels cost no allocation)."""
        if n > self._labels.shape[1]:
            self._labels = np.repeat(np.arange(len(self.matrices))[:, None], 2 * n, axis=1)
            self._labels.flags.writeable = False
        return self._labels[k, :n]

    def stacked_to_world(self, sensor: np.ndarray, positions_mm: np.ndarray,
                         quat_wxyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bodies of any sensors stacked (sensor (N,), positions (N, J, 3), quat_wxyz
        (N, J, 4)) -> their positions and orientations in the world: one batched matrix
        product each, whichever sensors the bodies come from."""
        pos = np.matmul(positions_mm, self.RT[sensor])
        pos += self.t[sensor][:, None]
        return pos, np.matmul(quat_wxyz, self.LT[sensor])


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
    width = max(max((len(g.members) for g in groups), default=0), 1)
    if not groups:
        return np.full((0, width), -1, np.int64)
    # one array from padded lists: a frame's few groups cost one numpy call, not one each
    return np.array([[*g.members, *[-1] * (width - len(g.members))] for g in groups], np.int64)
