"""Skeleton data model: joint sets, confidence levels, and a frame's bodies as numpy arrays."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from kinfuse.errors import FormatError


class Confidence(IntEnum):
    """Azure Kinect Body Tracking joint confidence (k4abt_joint_confidence_level_t)."""

    NONE = 0
    LOW = 1
    MEDIUM = 2
    HIGH = 3


# The paper's merge weights, indexed by Confidence.
DEFAULT_WEIGHTS = np.array([0.0, 0.25, 0.5, 1.0])


@dataclass(frozen=True)
class JointSet:
    """Names, kinematic parents and the left/right mirror map of a skeleton layout."""

    name: str
    joint_names: tuple[str, ...] = field(repr=False)
    parent_names: tuple[str | None, ...] = field(repr=False)
    pelvis: str = field(repr=False)
    torso: tuple[str, ...] = field(repr=False)  # joints stable enough to match bodies on
    parents: np.ndarray = field(init=False, repr=False)
    mirror: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        index = {n: i for i, n in enumerate(self.joint_names)}
        parents = np.array([-1 if p is None else index[p] for p in self.parent_names])
        swapped = [
            n.replace("LEFT", "\0").replace("RIGHT", "LEFT").replace("\0", "RIGHT")
            if "LEFT" in n or "RIGHT" in n
            else n.replace("Left", "\0").replace("Right", "Left").replace("\0", "Right")
            for n in self.joint_names
        ]
        object.__setattr__(self, "parents", parents)
        object.__setattr__(self, "mirror", np.array([index[n] for n in swapped]))

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    def index(self, name: str) -> int:
        return self.joint_names.index(name)

    @property
    def pelvis_index(self) -> int:
        return self.index(self.pelvis)

    @property
    def torso_indices(self) -> np.ndarray:
        return np.array([self.index(n) for n in self.torso])

    @property
    def bones(self) -> np.ndarray:
        """(B, 2) array of (parent, child) joint indices."""
        child = np.nonzero(self.parents >= 0)[0]
        return np.stack([self.parents[child], child], axis=1)


_K4ABT = [
    ("PELVIS", None), ("SPINE_NAVEL", "PELVIS"), ("SPINE_CHEST", "SPINE_NAVEL"),
    ("NECK", "SPINE_CHEST"), ("CLAVICLE_LEFT", "SPINE_CHEST"), ("SHOULDER_LEFT", "CLAVICLE_LEFT"),
    ("ELBOW_LEFT", "SHOULDER_LEFT"), ("WRIST_LEFT", "ELBOW_LEFT"), ("HAND_LEFT", "WRIST_LEFT"),
    ("HANDTIP_LEFT", "HAND_LEFT"), ("THUMB_LEFT", "WRIST_LEFT"), ("CLAVICLE_RIGHT", "SPINE_CHEST"),
    ("SHOULDER_RIGHT", "CLAVICLE_RIGHT"), ("ELBOW_RIGHT", "SHOULDER_RIGHT"),
    ("WRIST_RIGHT", "ELBOW_RIGHT"), ("HAND_RIGHT", "WRIST_RIGHT"), ("HANDTIP_RIGHT", "HAND_RIGHT"),
    ("THUMB_RIGHT", "WRIST_RIGHT"), ("HIP_LEFT", "PELVIS"), ("KNEE_LEFT", "HIP_LEFT"),
    ("ANKLE_LEFT", "KNEE_LEFT"), ("FOOT_LEFT", "ANKLE_LEFT"), ("HIP_RIGHT", "PELVIS"),
    ("KNEE_RIGHT", "HIP_RIGHT"), ("ANKLE_RIGHT", "KNEE_RIGHT"), ("FOOT_RIGHT", "ANKLE_RIGHT"),
    ("HEAD", "NECK"), ("NOSE", "HEAD"), ("EYE_LEFT", "HEAD"), ("EAR_LEFT", "HEAD"),
    ("EYE_RIGHT", "HEAD"), ("EAR_RIGHT", "HEAD"),
]  # fmt: skip

_KINECT_V2 = [
    ("SpineBase", None), ("SpineMid", "SpineBase"), ("Neck", "SpineShoulder"), ("Head", "Neck"),
    ("ShoulderLeft", "SpineShoulder"), ("ElbowLeft", "ShoulderLeft"), ("WristLeft", "ElbowLeft"),
    ("HandLeft", "WristLeft"), ("ShoulderRight", "SpineShoulder"), ("ElbowRight", "ShoulderRight"),
    ("WristRight", "ElbowRight"), ("HandRight", "WristRight"), ("HipLeft", "SpineBase"),
    ("KneeLeft", "HipLeft"), ("AnkleLeft", "KneeLeft"), ("FootLeft", "AnkleLeft"),
    ("HipRight", "SpineBase"), ("KneeRight", "HipRight"), ("AnkleRight", "KneeRight"),
    ("FootRight", "AnkleRight"), ("SpineShoulder", "SpineMid"), ("HandTipLeft", "HandLeft"),
    ("ThumbLeft", "HandLeft"), ("HandTipRight", "HandRight"), ("ThumbRight", "HandRight"),
]  # fmt: skip

K4ABT32 = JointSet(
    name="k4abt32",
    joint_names=tuple(n for n, _ in _K4ABT),
    parent_names=tuple(p for _, p in _K4ABT),
    pelvis="PELVIS",
    torso=("PELVIS", "SPINE_NAVEL", "SPINE_CHEST", "NECK", "SHOULDER_LEFT", "SHOULDER_RIGHT",
           "HIP_LEFT", "HIP_RIGHT"),
)
KINECT_V2_25 = JointSet(
    name="kinect_v2_25",
    joint_names=tuple(n for n, _ in _KINECT_V2),
    parent_names=tuple(p for _, p in _KINECT_V2),
    pelvis="SpineBase",
    torso=("SpineBase", "SpineMid", "SpineShoulder", "Neck", "ShoulderLeft", "ShoulderRight",
           "HipLeft", "HipRight"),
)
JOINT_SETS = {js.name: js for js in (K4ABT32, KINECT_V2_25)}


def joint_set(name: str, path=None, where=None) -> JointSet:
    """Look a joint set up by name; an unknown name is a FormatError naming the file."""
    try:
        return JOINT_SETS[name]
    except KeyError:
        raise FormatError(
            path or "<input>", where, f"unknown joint set {name!r} (known: {', '.join(JOINT_SETS)})"
        ) from None


@dataclass
class BodyFrame:
    """All bodies one sensor reported at one instant, as arrays (N bodies, J joints).

    positions_mm: (N, J, 3) float64 in the frame named by the stream (depth camera or world);
    quat_wxyz: (N, J, 4) float64 unit quaternions; confidence: (N, J) uint8 Confidence levels.
    """

    timestamp_usec: int
    frame_id: int
    ids: np.ndarray
    positions_mm: np.ndarray
    quat_wxyz: np.ndarray
    confidence: np.ndarray

    @classmethod
    def empty(cls, n_joints: int, timestamp_usec: int = 0, frame_id: int = 0) -> BodyFrame:
        return cls(
            timestamp_usec,
            frame_id,
            np.zeros(0, np.int64),
            np.zeros((0, n_joints, 3)),
            np.zeros((0, n_joints, 4)),
            np.zeros((0, n_joints), np.uint8),
        )

    @property
    def n_bodies(self) -> int:
        return len(self.ids)

    def select(self, mask) -> BodyFrame:
        """A frame with only the bodies picked by a boolean mask or index array."""
        return BodyFrame(
            self.timestamp_usec,
            self.frame_id,
            self.ids[mask],
            self.positions_mm[mask],
            self.quat_wxyz[mask],
            self.confidence[mask],
        )
