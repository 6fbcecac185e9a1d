"""Regenerate the format fixtures fmt_* here: `python tests/data/fmt_make_fixtures.py`.

- fmt_offline_processor.json: laid out exactly as Azure-Kinect-Samples offline_processor writes
  it (nlohmann::json, setw(4), keys sorted; float32 values printed as doubles), 4 frames with
  1, 2, 0, 1 bodies, frame_id 2 skipped (a capture without depth), SDK 1.1.2 names.
- fmt_ntu.skeleton: NTU RGB+D `.skeleton` text, 3 frames (1 body, 2 bodies, 0 bodies), with
  big uint64 tracking ids, metres, a joint "inferred" (1) and one "not tracked" (0).
The poses are a plausible standing person (joint offsets from the pelvis), not a recording.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

HERE = Path(__file__).parent

# Standing person, k4abt32 order, mm offsets from the pelvis in the depth camera frame (y down).
K4ABT_POSE = np.array([
    [0, 0, 0], [0, -190, -10], [0, -350, -20], [0, -560, -10], [-40, -520, -10],
    [-180, -520, 0], [-200, -240, 20], [-210, 0, 40], [-210, 80, 50], [-210, 150, 60],
    [-180, 60, 0], [40, -520, -10], [180, -520, 0], [200, -240, 20], [210, 0, 40],
    [210, 80, 50], [210, 150, 60], [180, 60, 0], [-100, 0, 0], [-110, 420, 20],
    [-110, 820, 40], [-110, 880, -80], [100, 0, 0], [110, 420, 20], [110, 820, 40],
    [110, 880, -80], [0, -700, -20], [0, -690, -110], [-35, -730, -90], [-80, -700, -20],
    [35, -730, -90], [80, -700, -20],
], dtype=float)

# Kinect v2 order, metres offsets from SpineBase in Kinect v2 camera space (x left, y up).
V2_POSE = np.array([
    [0, 0, 0], [0, 0.29, 0], [0, 0.56, 0], [0, 0.7, 0], [0.18, 0.5, 0], [0.2, 0.24, 0],
    [0.21, 0.0, 0], [0.21, -0.08, 0], [-0.18, 0.5, 0], [-0.2, 0.24, 0], [-0.21, 0.0, 0],
    [-0.21, -0.08, 0], [0.09, -0.02, 0], [0.1, -0.42, 0], [0.1, -0.82, 0], [0.1, -0.88, -0.1],
    [-0.09, -0.02, 0], [-0.1, -0.42, 0], [-0.1, -0.82, 0], [-0.1, -0.88, -0.1], [0, 0.5, 0],
    [0.21, -0.15, 0], [0.18, -0.06, 0], [-0.21, -0.15, 0], [-0.18, -0.06, 0],
])

K4ABT_NAMES = [
    "PELVIS", "SPINE_NAVEL", "SPINE_CHEST", "NECK", "CLAVICLE_LEFT", "SHOULDER_LEFT", "ELBOW_LEFT",
    "WRIST_LEFT", "HAND_LEFT", "HANDTIP_LEFT", "THUMB_LEFT", "CLAVICLE_RIGHT", "SHOULDER_RIGHT",
    "ELBOW_RIGHT", "WRIST_RIGHT", "HAND_RIGHT", "HANDTIP_RIGHT", "THUMB_RIGHT", "HIP_LEFT",
    "KNEE_LEFT", "ANKLE_LEFT", "FOOT_LEFT", "HIP_RIGHT", "KNEE_RIGHT", "ANKLE_RIGHT",
    "FOOT_RIGHT", "HEAD", "NOSE", "EYE_LEFT", "EAR_LEFT", "EYE_RIGHT", "EAR_RIGHT",
]
BONES = [
    ("SPINE_CHEST", "SPINE_NAVEL"), ("SPINE_NAVEL", "PELVIS"), ("SPINE_CHEST", "NECK"),
    ("NECK", "HEAD"), ("HEAD", "NOSE"), ("SPINE_CHEST", "CLAVICLE_LEFT"),
    ("CLAVICLE_LEFT", "SHOULDER_LEFT"), ("SHOULDER_LEFT", "ELBOW_LEFT"),
    ("ELBOW_LEFT", "WRIST_LEFT"), ("WRIST_LEFT", "HAND_LEFT"), ("HAND_LEFT", "HANDTIP_LEFT"),
    ("WRIST_LEFT", "THUMB_LEFT"), ("PELVIS", "HIP_LEFT"), ("HIP_LEFT", "KNEE_LEFT"),
    ("KNEE_LEFT", "ANKLE_LEFT"), ("ANKLE_LEFT", "FOOT_LEFT"), ("NOSE", "EYE_LEFT"),
    ("EYE_LEFT", "EAR_LEFT"), ("SPINE_CHEST", "CLAVICLE_RIGHT"),
    ("CLAVICLE_RIGHT", "SHOULDER_RIGHT"), ("SHOULDER_RIGHT", "ELBOW_RIGHT"),
    ("ELBOW_RIGHT", "WRIST_RIGHT"), ("WRIST_RIGHT", "HAND_RIGHT"), ("HAND_RIGHT", "HANDTIP_RIGHT"),
    ("WRIST_RIGHT", "THUMB_RIGHT"), ("PELVIS", "HIP_RIGHT"), ("HIP_RIGHT", "KNEE_RIGHT"),
    ("KNEE_RIGHT", "ANKLE_RIGHT"), ("ANKLE_RIGHT", "FOOT_RIGHT"), ("NOSE", "EYE_RIGHT"),
    ("EYE_RIGHT", "EAR_RIGHT"),
]


def f32(x):
    """float32 values as the C++ sample prints them (converted to double)."""
    return np.asarray(x, np.float32).astype(float).tolist()


def offline_processor(path: Path) -> None:
    rng = np.random.default_rng(11)
    frames = []
    ts0 = 1_144_211
    for frame_id, n_bodies in zip([0, 1, 3, 4], [1, 2, 0, 1], strict=True):
        bodies = []
        for b in range(n_bodies):
            pelvis = np.array([-300.0 + 650 * b, 200.0, 2400 + 300 * b]) + [5 * frame_id, 0, 0]
            pos = pelvis + K4ABT_POSE + rng.normal(0, 3, K4ABT_POSE.shape)
            q = rng.normal(size=(32, 4)) * 0.1 + [0.7, -0.1, 0.7, 0.1]
            q /= np.linalg.norm(q, axis=1, keepdims=True)
            bodies.append({"body_id": 1 + b, "joint_orientations": f32(q),
                           "joint_positions": f32(pos)})
        frames.append({"bodies": bodies, "frame_id": frame_id, "num_bodies": n_bodies,
                       "timestamp_usec": ts0 + 33_333 * frame_id})
    doc = {
        "bone_list": [list(b) for b in BONES],
        "frames": frames,
        "joint_names": K4ABT_NAMES,
        "k4abt_sdk_version": "1.1.2",
        "source_file": "C:\\captures\\[room A] cam_1.mkv",
    }
    path.write_text(json.dumps(doc, indent=4, sort_keys=True) + "\n")


def ntu(path: Path) -> None:
    rng = np.random.default_rng(12)
    ids = [72057594037931101, 72057594037931107]
    per_frame = [1, 2, 0]
    lines = [str(len(per_frame))]
    for f, n_bodies in enumerate(per_frame):
        lines.append(str(n_bodies))
        for b in range(n_bodies):
            lines.append(f"{ids[b]} 0 1 1 1 1 0 0.02764709 0.05647095 2")
            lines.append("25")
            base = np.array([0.2 - 0.6 * b + 0.01 * f, 0.17, 3.78 + 0.3 * b])
            pos = base + V2_POSE + rng.normal(0, 0.003, V2_POSE.shape)
            for j, (x, y, z) in enumerate(pos):
                q = rng.normal(size=4) * 0.1 + [0.2, 0.05, 0.97, -0.12]
                q /= np.linalg.norm(q)
                if j in (15, 19, 21, 22, 23, 24):  # feet and hand tips carry no orientation
                    q = np.zeros(4)
                state = 2
                if f == 0 and j == 11:
                    state = 1
                if f == 1 and b == 1 and j == 19:
                    state = 0
                depth = (256 + 360 * x / z, 212 - 360 * y / z)
                color = (960 + 1060 * x / z, 540 - 1060 * y / z)
                lines.append(" ".join(f"{v:.7g}" for v in (x, y, z, *depth, *color, *q))
                             + f" {state}")
    path.write_text("\n".join(lines) + "\n")  # the dataset's files use CRLF or LF; LF here


if __name__ == "__main__":
    offline_processor(HERE / "fmt_offline_processor.json")
    ntu(HERE / "fmt_ntu.skeleton")
