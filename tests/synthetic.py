"""A tiny synthetic rig for fuse's tests and benchmarks (the real simulator is kinfuse.record.sim).

People are offset copies of one k4abt32 skeleton walking on circles (with a little gait motion);
sensors stand around the room looking at its centre. Each sensor reports the people in its field
of view with Gaussian jitter, a constant per-track bias, some LOW-confidence joints with larger
errors, left/right swapped for people facing away, and a new body id when a person re-enters.
Ground truth is written in the format of kinfuse.io.truth, so score.py can be tested on it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kinfuse.geometry import apply_transform, invert_transform, make_transform
from kinfuse.io.bodies_jsonl import BodiesJsonlWriter
from kinfuse.io.extrinsics import Extrinsics, write_extrinsics
from kinfuse.io.truth import TruthFrame, TruthWriter
from kinfuse.skeleton import K4ABT32, BodyFrame, Confidence

FRAME_USEC = 33_333
SUBORDINATE_DELAY_USEC = 160

# k4abt32 rest pose in a person frame: x to the person's right, y forward, z up, mm.
_REST = {
    "PELVIS": (0, 0, 950), "SPINE_NAVEL": (0, 5, 1130), "SPINE_CHEST": (0, 0, 1300),
    "NECK": (0, 0, 1500), "HEAD": (0, 10, 1620), "NOSE": (0, 100, 1640),
    "CLAVICLE_LEFT": (-40, 0, 1460), "SHOULDER_LEFT": (-180, 0, 1440),
    "ELBOW_LEFT": (-200, 0, 1160), "WRIST_LEFT": (-210, 30, 900), "HAND_LEFT": (-215, 40, 820),
    "HANDTIP_LEFT": (-220, 50, 740), "THUMB_LEFT": (-185, 70, 830),
    "HIP_LEFT": (-100, 0, 930), "KNEE_LEFT": (-100, 25, 500), "ANKLE_LEFT": (-100, 0, 80),
    "FOOT_LEFT": (-100, 130, 25), "EYE_LEFT": (-35, 85, 1670), "EAR_LEFT": (-75, 0, 1640),
}  # fmt: skip


def rest_pose() -> np.ndarray:
    """(32, 3) rest skeleton; right-side joints mirror the left ones."""
    pose = np.zeros((K4ABT32.n_joints, 3))
    for name, xyz in _REST.items():
        pose[K4ABT32.index(name)] = xyz
        if "LEFT" in name:
            pose[K4ABT32.index(name.replace("LEFT", "RIGHT"))] = (-xyz[0], xyz[1], xyz[2])
    return pose


def look_at(position_mm, target_mm) -> np.ndarray:
    """sensor_to_world of a depth camera (x right, y down, z forward) at position, facing target."""
    z = np.asarray(target_mm, float) - position_mm
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    return make_transform(np.stack([x, np.cross(z, x), z], axis=1), position_mm)


@dataclass
class Rig:
    """Sensors and people of a synthetic session (all sizes in mm, world z up)."""

    sensor_to_world: dict[str, np.ndarray]
    centres_mm: np.ndarray  # (P, 2) circle centres
    radii_mm: np.ndarray  # (P,)
    speeds_rad_s: np.ndarray  # (P,) signed angular speed
    phases: np.ndarray  # (P,)
    seed: int = 0
    jitter_mm: float = 12.0
    bias_mm: float = 20.0
    low_fraction: float = 0.1
    low_jitter_mm: float = 60.0
    fov_deg: float = 70.0
    max_range_mm: float = 6000.0
    flips: bool = True
    # A mirrored body's face goes to the camera's side of the head too, as real k4abt does (it
    # fits a body facing the sensor); False: only the labels swap (a face that gives it away).
    mirror_face: bool = True
    people_ids: list[int] = field(default_factory=list)


def make_rig(n_sensors: int = 2, n_people: int = 3, seed: int = 0, room_mm: float = 6000.0,
             **options) -> Rig:
    """Sensors evenly around a square room looking at its centre; people on circles inside."""
    rng = np.random.default_rng(seed)
    half = room_mm / 2
    poses = {}
    for k in range(n_sensors):
        a = 2 * np.pi * k / n_sensors + np.pi / 4
        pos = np.array([half * np.cos(a), half * np.sin(a), 1400.0 + 100 * k])
        poses[f"s{k}"] = look_at(pos, [0.0, 0.0, 900.0])
    # Circles placed on a grid so people do not walk through each other.
    cols = int(np.ceil(np.sqrt(n_people)))
    step = 1600.0
    grid = [((i % cols) - (cols - 1) / 2, (i // cols) - (cols - 1) / 2) for i in range(n_people)]
    centres = np.array(grid, float).reshape(-1, 2) * step
    radii = rng.uniform(350, 600, n_people)
    speeds = rng.uniform(0.8, 1.4, n_people) / (radii / 1000) * rng.choice([-1, 1], n_people)
    phases = rng.uniform(0, 2 * np.pi, n_people)
    return Rig(poses, centres, radii, speeds, phases, seed=seed,
               people_ids=list(range(1, n_people + 1)), **options)


def people_at(rig: Rig, t_s: float) -> tuple[np.ndarray, np.ndarray]:
    """True world joints (P, J, 3) and facing directions (P, 2) at time t_s."""
    rest = rest_pose()
    a = rig.phases + rig.speeds_rad_s * t_s
    centre = rig.centres_mm + rig.radii_mm[:, None] * np.stack([np.cos(a), np.sin(a)], 1)
    tangent = np.sign(rig.speeds_rad_s)[:, None] * np.stack([-np.sin(a), np.cos(a)], 1)
    # Person frame: y along the tangent (forward), x = forward x up (right).
    fwd = np.concatenate([tangent, np.zeros((len(a), 1))], 1)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    R = np.stack([right, fwd, np.broadcast_to([0.0, 0, 1], fwd.shape)], axis=2)  # (P, 3, 3)
    # Gait: legs and arms swing along the forward axis in opposite phase.
    swing = np.sin(2 * np.pi * 1.8 * t_s + rig.phases)[:, None]
    local = np.broadcast_to(rest, (len(a),) + rest.shape).copy()
    side = np.sign(rest[:, 0])  # -1 left, +1 right, 0 middle
    limb = np.array([n.split("_")[0] in ("KNEE", "ANKLE", "FOOT", "ELBOW", "WRIST", "HAND",
                                         "HANDTIP", "THUMB") for n in K4ABT32.joint_names])
    arm = np.array([n.split("_")[0] in ("ELBOW", "WRIST", "HAND", "HANDTIP", "THUMB")
                    for n in K4ABT32.joint_names])
    amp = np.where(arm, -1.0, 1.0) * limb * side * 150.0
    local[:, :, 1] += swing * amp[None]
    world = np.einsum("pij,pkj->pki", R, local)
    world[:, :, :2] += centre[:, None, :]
    return world, tangent


_HEAD = K4ABT32.index("HEAD")
_FACE = [K4ABT32.index(n) for n in ("NOSE", "EYE_LEFT", "EYE_RIGHT", "EAR_LEFT", "EAR_RIGHT")]


@dataclass
class _SensorState:
    next_body_id: int = 1
    body_of: dict = field(default_factory=dict)  # person index -> body id while visible
    bias: dict = field(default_factory=dict)  # body id -> (3,) bias


def simulate_frames(rig: Rig, seconds: float, sensors: list[str] | None = None):
    """Yield (master_usec, truth TruthFrame, {sensor: BodyFrame in sensor coords, device time})."""
    rng = np.random.default_rng(rig.seed + 1)
    sensors = sensors or list(rig.sensor_to_world)
    world_to_sensor = {s: invert_transform(rig.sensor_to_world[s]) for s in sensors}
    states = {s: _SensorState() for s in sensors}
    mirror = K4ABT32.mirror
    pelvis = K4ABT32.pelvis_index
    J = K4ABT32.n_joints
    n_frames = int(round(seconds * 1e6 / FRAME_USEC))
    P = len(rig.people_ids)
    for k in range(n_frames):
        master = k * FRAME_USEC
        truth_pos, _ = people_at(rig, master / 1e6)
        sources = [{} for _ in range(P)]
        flipped = [[] for _ in range(P)]
        frames = {}
        for i, s in enumerate(sensors):
            t_capture = master + SUBORDINATE_DELAY_USEC * i
            pos_w, facing = people_at(rig, t_capture / 1e6)
            cam = apply_transform(world_to_sensor[s], pos_w)  # (P, J, 3)
            p = cam[:, pelvis]
            rng_mm = np.linalg.norm(p, axis=1)
            angle = np.degrees(np.arctan2(np.abs(p[:, 0]), p[:, 2]))
            visible = (p[:, 2] > 0) & (angle < rig.fov_deg / 2) & (rng_mm < rig.max_range_mm)
            st = states[s]
            to_sensor = rig.sensor_to_world[s][:2, 3] - pos_w[:, pelvis, :2]
            to_sensor /= np.linalg.norm(to_sensor, axis=1, keepdims=True)
            away = np.sum(facing * to_sensor, axis=1) < -0.2
            ids, rows, confs = [], [], []
            for person in range(P):
                if not visible[person]:
                    st.body_of.pop(person, None)
                    continue
                if person not in st.body_of:
                    st.body_of[person] = st.next_body_id
                    st.bias[st.next_body_id] = rng.normal(0, rig.bias_mm, 3)
                    st.next_body_id += 1
                bid = st.body_of[person]
                conf = np.full(J, Confidence.MEDIUM, np.uint8)
                low = rng.random(J) < rig.low_fraction
                conf[low] = Confidence.LOW
                noise = rng.normal(0, 1, (J, 3)) * np.where(low, rig.low_jitter_mm, rig.jitter_mm)[:, None]
                joints = cam[person] + noise + st.bias[bid]
                if rig.flips and away[person]:
                    joints, conf = joints[mirror], conf[mirror]
                    if rig.mirror_face:  # reflected through the head's frontal plane
                        f = world_to_sensor[s][:3, :2] @ facing[person]
                        ahead = (joints[_FACE] - joints[_HEAD]) @ f
                        joints[_FACE] -= 2 * ahead[:, None] * f
                    flipped[person].append(s)
                ids.append(bid)
                rows.append(joints)
                confs.append(conf)
                sources[person][s] = bid
            if ids:
                pos = np.stack(rows)
                quat = np.broadcast_to([1.0, 0, 0, 0], pos.shape[:2] + (4,)).copy()
                frame = BodyFrame(t_capture, k, np.array(ids), pos, quat, np.stack(confs))
            else:
                frame = BodyFrame.empty(J, t_capture, k)
            frames[s] = frame
        truth = TruthFrame(master, np.array(rig.people_ids), truth_pos, sources, flipped)
        yield master, truth, frames


def write_session(rig: Rig, session_dir, seconds: float, device_offset_usec: int = 1_000_000):
    """Write `<sensor>.bodies.jsonl` (sensor i's device clock runs (i + 1) x device_offset_usec
    ahead of the master clock; the header's time_offset_usec takes it back), truth/people.jsonl,
    truth/extrinsics.json and session.json; return the stream paths."""
    d = Path(session_dir)
    (d / "truth").mkdir(parents=True, exist_ok=True)
    sensors = list(rig.sensor_to_world)
    offsets = {s: device_offset_usec * (i + 1) for i, s in enumerate(sensors)}
    paths = {s: d / f"{s}.bodies.jsonl" for s in sensors}
    writers = {s: BodiesJsonlWriter(paths[s], s, time_offset_usec=-offsets[s]) for s in sensors}
    with TruthWriter(d / "truth" / "people.jsonl", sensors, rig.people_ids) as truth_out:
        for _, truth, frames in simulate_frames(rig, seconds):
            truth_out.write(truth)
            for s, frame in frames.items():
                frame.timestamp_usec += offsets[s]
                writers[s].write(frame)
    for w in writers.values():
        w.close()
    write_extrinsics(d / "truth" / "extrinsics.json", Extrinsics(dict(rig.sensor_to_world)))
    session = {"kinfuse": "session", "version": 1, "sensors": sensors,
               "bodies": {s: paths[s].name for s in sensors},
               "truth": {"extrinsics": "truth/extrinsics.json", "people": "truth/people.jsonl"}}
    (d / "session.json").write_text(json.dumps(session, indent=2) + "\n")
    return [paths[s] for s in sensors]
