"""Synthetic calibration data: a person walking seen by sensors at known poses, and clouds.

Helpers for the calibrate tests (imported by them), plus checks that the generator itself is
right (so a failing calibration test points at the calibration, not at the data).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from kinfuse.geometry import invert_transform, make_transform, matrix_to_quat
from kinfuse.io.bodies_jsonl import BodiesJsonlWriter
from kinfuse.skeleton import K4ABT32, BodyFrame, Confidence

# A standing body in its own frame (mm): x to its right, y forward, z up; pelvis at 950 mm.
_TEMPLATE = {
    "PELVIS": (0, 0, 950), "SPINE_NAVEL": (0, 10, 1130), "SPINE_CHEST": (0, 0, 1300),
    "NECK": (0, 0, 1480), "CLAVICLE_LEFT": (-40, 0, 1440), "SHOULDER_LEFT": (-180, 0, 1420),
    "ELBOW_LEFT": (-220, 0, 1140), "WRIST_LEFT": (-230, 20, 900), "HAND_LEFT": (-235, 30, 830),
    "HANDTIP_LEFT": (-235, 40, 760), "THUMB_LEFT": (-200, 70, 840),
    "CLAVICLE_RIGHT": (40, 0, 1440), "SHOULDER_RIGHT": (180, 0, 1420),
    "ELBOW_RIGHT": (220, 0, 1140), "WRIST_RIGHT": (230, 20, 900), "HAND_RIGHT": (235, 30, 830),
    "HANDTIP_RIGHT": (235, 40, 760), "THUMB_RIGHT": (200, 70, 840),
    "HIP_LEFT": (-100, 0, 930), "KNEE_LEFT": (-110, 20, 500), "ANKLE_LEFT": (-110, 0, 80),
    "FOOT_LEFT": (-110, 140, 30), "HIP_RIGHT": (100, 0, 930), "KNEE_RIGHT": (110, 20, 500),
    "ANKLE_RIGHT": (110, 0, 80), "FOOT_RIGHT": (110, 140, 30), "HEAD": (0, 20, 1620),
    "NOSE": (0, 110, 1640), "EYE_LEFT": (-35, 90, 1670), "EAR_LEFT": (-75, 10, 1650),
    "EYE_RIGHT": (35, 90, 1670), "EAR_RIGHT": (75, 10, 1650),
}  # fmt: skip
TEMPLATE_MM = np.array([_TEMPLATE[n] for n in K4ABT32.joint_names], dtype=float)
J = K4ABT32.n_joints
DATA = Path(__file__).parent / "data"


def look_at(position_mm, target_mm, up=(0, 0, 1)) -> np.ndarray:
    """sensor_to_world of a camera at `position_mm` looking at `target_mm` (x right, y down)."""
    p, t = np.asarray(position_mm, float), np.asarray(target_mm, float)
    z = (t - p) / np.linalg.norm(t - p)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_transform(np.stack([x, y, z], axis=1), p)


def two_sensor_poses(angle_deg: float = 90.0, distance_mm: float = 3000.0,
                     height_mm: float = 1500.0) -> dict[str, np.ndarray]:
    """Two sensors looking at the room centre (0, 0), `angle_deg` apart."""
    poses = {}
    for name, a in (("k0", 0.0), ("k1", np.radians(angle_deg))):
        pos = (-distance_mm * np.cos(a), -distance_mm * np.sin(a), height_mm)
        poses[name] = look_at(pos, (0, 0, 900))
    return poses


def walk_path(seconds: float = 20.0, rate_hz: float = 30.0, radius_mm: float = 900.0,
              still: bool = False, aperiodic: bool = False):
    """Times (usec) and pelvis-level positions / headings of a person walking a figure eight
    (with `aperiodic`, at a varying pace: a periodic walk looks the same 10 s later, and
    mirrored 5 s later, which no time-offset or mirror test can tell apart)."""
    t = np.arange(0, seconds, 1 / rate_hz)
    if still:
        xy = np.zeros((len(t), 2)) + [100, 50]
        heading = np.full(len(t), 0.3)
    else:
        w = 2 * np.pi / 10.0
        ph = w * t + (0.9 * np.sin(2 * np.pi * t / 23.0) + 0.4 * t / 10 if aperiodic else 0.0)
        xy = np.stack([radius_mm * np.sin(ph), radius_mm * np.sin(ph) * np.cos(ph)], 1)
        v = np.gradient(xy, axis=0)
        heading = np.arctan2(v[:, 0], v[:, 1])  # angle of body forward (+y) toward +x
    return (t * 1e6).astype(np.int64), xy, heading


def world_joints(xy, heading, t_s):
    """(F, J, 3) true joints in the world and (F, 3, 3) body rotations (body -> world)."""
    c, s = np.cos(-heading), np.sin(-heading)
    R = np.zeros((len(xy), 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1
    body = np.broadcast_to(TEMPLATE_MM, (len(xy), J, 3)).copy()
    swing = 150 * np.sin(2 * np.pi * 0.9 * t_s)  # arms and legs swing while walking
    for name, sign in (("WRIST_LEFT", 1), ("HAND_LEFT", 1), ("HANDTIP_LEFT", 1), ("THUMB_LEFT", 1),
                       ("WRIST_RIGHT", -1), ("HAND_RIGHT", -1), ("HANDTIP_RIGHT", -1),
                       ("THUMB_RIGHT", -1), ("ANKLE_LEFT", -1), ("FOOT_LEFT", -1),
                       ("ANKLE_RIGHT", 1), ("FOOT_RIGHT", 1)):
        body[:, K4ABT32.index(name), 1] += sign * swing
    pos = np.einsum("fij,fkj->fki", R, body)
    pos[..., :2] += xy[:, None, :]
    return pos, R


def sensor_bodies(world_pos, body_R, sensor_to_world, rng, noise_mm=12.0, bias_mm=15.0,
                  flip_when_behind=True, low_fraction=0.1):
    """What one sensor reports: joints in its frame with noise, a slow bias, flips, LOW joints.

    Returns positions (F, J, 3), quats (F, J, 4), confidence (F, J), flipped (F,) bool.
    """
    W2S = invert_transform(sensor_to_world)
    F = len(world_pos)
    pos = world_pos @ W2S[:3, :3].T + W2S[:3, 3]
    # Extremities jitter more than the torso.
    scale = np.ones(J)
    for n in ("HAND", "HANDTIP", "THUMB", "WRIST", "FOOT", "ANKLE"):
        for side in ("LEFT", "RIGHT"):
            scale[K4ABT32.index(f"{n}_{side}")] = 2.0
    pos = pos + rng.normal(0, noise_mm, (F, J, 3)) * scale[None, :, None]
    drift = np.cumsum(rng.normal(0, 1, (F, 3)), axis=0)
    drift = bias_mm * drift / max(np.abs(drift).max(), 1e-9)
    pos = pos + drift[:, None, :]
    R = np.einsum("ij,fjk->fik", W2S[:3, :3], body_R)
    q = np.broadcast_to(matrix_to_quat(R)[:, None, :], (F, J, 4)).copy()
    q = q + rng.normal(0, 0.03, q.shape)  # a few degrees of orientation noise, like the SDK's
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    # The person faces away when their forward (+y body) points away from the sensor.
    to_sensor = sensor_to_world[:3, 3] - world_pos[:, K4ABT32.pelvis_index]
    forward = body_R[:, :, 1]
    flipped = np.sum(forward * to_sensor, axis=1) < 0 if flip_when_behind else np.zeros(F, bool)
    pos[flipped] = pos[flipped][:, K4ABT32.mirror]
    conf = np.full((F, J), Confidence.MEDIUM, np.uint8)
    conf[rng.random((F, J)) < low_fraction] = Confidence.LOW
    return pos, q, conf, flipped


def make_session(seconds=20.0, angle_deg=90.0, seed=0, still=False, noise_mm=12.0,
                 bias_mm=15.0, n_sensors=2, poses=None, time_shift_usec=None, flips=None,
                 aperiodic=False):
    """Synthetic bodies for every sensor: {sensor: (t_usec, pos, quat, conf)}, true poses.

    `flips`, when a dict, receives each sensor's (F,) flipped-frame flags."""
    rng = np.random.default_rng(seed)
    if poses is None:
        if n_sensors == 2:
            poses = two_sensor_poses(angle_deg)
        else:
            poses = {f"k{i}": look_at((3200 * np.cos(a), 3200 * np.sin(a), 1600), (0, 0, 900))
                     for i, a in enumerate(np.linspace(0, 2 * np.pi, n_sensors, endpoint=False))}
    t_usec, xy, heading = walk_path(seconds, still=still, aperiodic=aperiodic)
    world_pos, body_R = world_joints(xy, heading, t_usec / 1e6)
    out = {}
    for i, (name, T) in enumerate(poses.items()):
        pos, q, conf, flipped = sensor_bodies(world_pos, body_R, T, rng, noise_mm, bias_mm)
        if flips is not None:
            flips[name] = flipped
        shift = 0 if time_shift_usec is None else time_shift_usec * i
        out[name] = (t_usec + shift, pos, q, conf)
    return out, poses


def write_streams(tmp_path, session, body_ids=None) -> list:
    """Write each sensor's synthetic bodies as `<sensor>.bodies.jsonl`; return the paths."""
    paths = []
    for i, (name, (t, pos, q, conf)) in enumerate(session.items()):
        path = tmp_path / f"{name}.bodies.jsonl"
        bid = 1 if body_ids is None else body_ids[i]
        with BodiesJsonlWriter(path, sensor=name) as w:
            for k in range(len(t)):
                w.write(BodyFrame(int(t[k]), k, np.array([bid]), pos[k:k + 1], q[k:k + 1],
                                  conf[k:k + 1]))
        paths.append(path)
    return paths


def test_look_at_axes_follow_the_kinect_convention():
    T = look_at((0, 0, 1000), (1000, 0, 1000))
    np.testing.assert_allclose(T[:3, 2], [1, 0, 0], atol=1e-12)  # z forward
    np.testing.assert_allclose(T[:3, 0], [0, -1, 0], atol=1e-12)  # x right
    np.testing.assert_allclose(T[:3, 1], [0, 0, -1], atol=1e-12)  # y down


def test_synthetic_bodies_are_the_world_joints_in_each_sensor_frame():
    session, poses = make_session(seconds=2, noise_mm=0, bias_mm=0)
    (_, p0, _, _), (_, p1, _, _) = session["k0"], session["k1"]
    w0 = p0 @ poses["k0"][:3, :3].T + poses["k0"][:3, 3]
    w1 = p1 @ poses["k1"][:3, :3].T + poses["k1"][:3, 3]
    centre = K4ABT32.mirror == np.arange(J)
    np.testing.assert_allclose(w0[:, centre], w1[:, centre], atol=1e-6)


# --- depth: ray-cast a floor, calibration boxes and the person (a capsule-ish cylinder) ----------

BOXES_MM = [  # (centre x, y, size x, y, z, yaw deg): objects in line 2.5-3 m from both sensors
    (600, -700, 400, 400, 700, 30), (1000, 0, 500, 300, 900, -20), (600, 700, 350, 450, 500, 50),
]


def depth_intrinsics():
    from kinfuse.camera import CameraCalibration

    return CameraCalibration.from_file(DATA / "calibration.json", depth_mode="NFOV_UNBINNED").depth


def _box_mesh(cx, cy, sx, sy, sz, yaw):
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_box(sx, sy, sz)
    m.translate((-sx / 2, -sy / 2, 0))
    m.rotate(o3d.geometry.get_rotation_matrix_from_xyz((0, 0, np.radians(yaw))), center=(0, 0, 0))
    m.translate((cx, cy, 0))
    return m


def render_depth(sensor_to_world, intrinsics, person_xy=None, boxes=BOXES_MM, floor=True,
                 noise_mm=0.0, rng=None, stride=1):
    """A depth image (H, W) uint16 mm of the synthetic room seen from `sensor_to_world`."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    meshes = [_box_mesh(*b) for b in boxes]
    if floor:
        meshes.append(_box_mesh(0, 0, 12000, 12000, 1, 0).translate((0, 0, -1)))
    if person_xy is not None:
        body = o3d.geometry.TriangleMesh.create_cylinder(radius=180, height=1700, resolution=24)
        meshes.append(body.translate((person_xy[0], person_xy[1], 850)))
    for m in meshes:
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
    rays = intrinsics.ray_table()
    valid = ~np.isnan(rays[..., 0])
    r = np.where(valid[..., None], rays, 0.0)
    R, t = sensor_to_world[:3, :3], sensor_to_world[:3, 3]
    d = r @ R.T
    o = np.broadcast_to(t, d.shape)
    hit = scene.cast_rays(o3d.core.Tensor(np.concatenate([o, d], -1).astype(np.float32)))
    z = hit["t_hit"].numpy().astype(float)  # rays have z = 1 in the camera: t is the depth
    z[~np.isfinite(z) | ~valid | (z > 5500)] = 0
    if noise_mm:
        z = np.where(z > 0, z + (rng or np.random.default_rng(0)).normal(0, noise_mm, z.shape), 0)
    return np.clip(z, 0, 65535).astype(np.uint16)


def sensor_inputs(session, poses, depth_every=15, noise_mm=1.5, with_depth=True, seed=1,
                  boxes=BOXES_MM, person=True):
    """SensorInput objects with bodies and ray-cast depth (2 fps) for every synthetic sensor;
    `boxes` and `person` choose what stands in the depth besides the floor."""
    from support import ArrayDepthSource

    from kinfuse.calibrate.bodies import SensorBodies
    from kinfuse.calibrate.sources import SensorInput
    from kinfuse.skeleton import BodyFrame

    rng = np.random.default_rng(seed)
    intr = depth_intrinsics() if with_depth else None
    t0, _, _, _ = next(iter(session.values()))
    _, xy, _ = walk_path(len(t0) / 30.0)
    out = []
    for name, (t, pos, q, conf) in session.items():
        frames = (BodyFrame(int(t[k]), k, np.array([1]), pos[k:k + 1], q[k:k + 1], conf[k:k + 1])
                  for k in range(len(t)))
        inp = SensorInput(name, SensorBodies.from_frames(name, K4ABT32, frames))
        if with_depth:
            depth = [(int(t[k]), render_depth(poses[name], intr, xy[k] if person else None,
                                               boxes=boxes, noise_mm=noise_mm, rng=rng))
                     for k in range(0, len(t), depth_every)]
            g = -poses[name][:3, :3].T @ np.array([0, 0, 1.0])  # gravity (down) in the sensor
            inp.depth = ArrayDepthSource(name, depth, intr, gravity_down=g)
        out.append(inp)
    return out


def test_rendered_depth_sees_the_floor_at_the_right_distance():
    from kinfuse.camera import depth_to_points

    intr = depth_intrinsics()
    T = look_at((-3000, 0, 1500), (0, 0, 0))
    depth = render_depth(T, intr, boxes=[])
    pts = depth_to_points(depth, intr, stride=4)
    world = pts @ T[:3, :3].T + T[:3, 3]
    assert len(pts) > 1000
    np.testing.assert_allclose(world[:, 2], 0.0, atol=1.0)  # every hit is on the floor plane
