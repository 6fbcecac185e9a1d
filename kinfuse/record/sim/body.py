"""Bodies: per-person proportions, a parametric walking gait for the 32 k4abt joints, joint
orientations built from the bones, and capsule-like meshes for ray casting.

Everything is vectorised over people. Local body axes are forward f, left l, up u (world z); a
pose is built in those axes from the gait phase and amplitude (0 standing, 1 walking) plus, for
people exercising in place, the state's Posture (extra hip, knee, trunk, shoulder and elbow
angles; planted feet keep their place on the floor while the hips move), then placed at the
person's floor position and heading.

Joint orientation convention (k4abt style, right-handed, columns of the rotation are the joint's
axes in the parent frame): X along the bone towards the joint's child (leaf joints continue their
parent bone, face joints share the head's frame), Z the body's left direction made orthogonal to
X (forward for the clavicles, whose bone is lateral), Y = Z x X. Joints on the right side are
turned 180 degrees about Y (X and Z negated), mirroring the left as the SDK's convention does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kinfuse.record.sim.walkers import CrowdState
from kinfuse.skeleton import K4ABT32

J = K4ABT32.n_joints
_I = {n: i for i, n in enumerate(K4ABT32.joint_names)}

# Segment lengths and offsets as fractions of standing height (adult anthropometry, rounded).
PROPORTIONS = {
    "hip_lat": 0.050, "hip_drop": 0.010, "thigh": 0.245, "shin": 0.245, "ankle_h": 0.040,
    "foot": 0.085, "navel": 0.105, "chest": 0.115, "neck": 0.110, "head": 0.075,
    "clav_lat": 0.020, "clav_up": 0.075, "shoulder_lat": 0.105, "shoulder_up": 0.070,
    "upper_arm": 0.170, "forearm": 0.145, "hand": 0.045, "handtip": 0.050, "thumb": 0.050,
}  # fmt: skip
STRIDE_PER_HEIGHT = 0.8  # one full gait cycle (two steps) per 0.8 body heights

# Mesh segments: (joint a, joint b, lateral radius, forward radius, extend a, extend b), all as
# fractions of height; each becomes a capped elliptic prism from a to b extended along the bone.
SEGMENTS = [
    ("PELVIS", "NECK", 0.085, 0.060, 0.050, -0.010),
    ("SHOULDER_LEFT", "SHOULDER_RIGHT", 0.032, 0.032, 0.010, 0.010),
    ("NECK", "HEAD", 0.028, 0.028, 0.000, -0.030),
    ("NECK", "HEAD", 0.042, 0.052, -0.035, 0.060),
    ("SHOULDER_LEFT", "ELBOW_LEFT", 0.027, 0.027, 0.010, 0.010),
    ("SHOULDER_RIGHT", "ELBOW_RIGHT", 0.027, 0.027, 0.010, 0.010),
    ("ELBOW_LEFT", "WRIST_LEFT", 0.022, 0.022, 0.010, 0.010),
    ("ELBOW_RIGHT", "WRIST_RIGHT", 0.022, 0.022, 0.010, 0.010),
    ("WRIST_LEFT", "HANDTIP_LEFT", 0.012, 0.025, 0.005, 0.005),
    ("WRIST_RIGHT", "HANDTIP_RIGHT", 0.012, 0.025, 0.005, 0.005),
    ("HIP_LEFT", "KNEE_LEFT", 0.045, 0.045, 0.000, 0.010),
    ("HIP_RIGHT", "KNEE_RIGHT", 0.045, 0.045, 0.000, 0.010),
    ("KNEE_LEFT", "ANKLE_LEFT", 0.030, 0.030, 0.010, 0.010),
    ("KNEE_RIGHT", "ANKLE_RIGHT", 0.030, 0.030, 0.010, 0.010),
    ("ANKLE_LEFT", "FOOT_LEFT", 0.020, 0.022, 0.025, 0.010),
    ("ANKLE_RIGHT", "FOOT_RIGHT", 0.020, 0.022, 0.025, 0.010),
]  # fmt: skip
_SEG_A = np.array([_I[s[0]] for s in SEGMENTS])
_SEG_B = np.array([_I[s[1]] for s in SEGMENTS])
_SEG_DIMS = np.array([s[2:] for s in SEGMENTS])  # (S, 4)
PRISM_SIDES = 8

_FACE = ["NOSE", "EYE_LEFT", "EAR_LEFT", "EYE_RIGHT", "EAR_RIGHT"]
_RIGHT = np.array(["RIGHT" in n for n in K4ABT32.joint_names])


def _bone_targets() -> tuple[np.ndarray, np.ndarray]:
    """Per joint the (from, to) joints whose direction is its X axis."""
    children: dict[int, list[int]] = {}
    for j, p in enumerate(K4ABT32.parents):
        children.setdefault(int(p), []).append(j)
    prefer = {"PELVIS": "SPINE_NAVEL", "SPINE_CHEST": "NECK", "WRIST_LEFT": "HAND_LEFT",
              "WRIST_RIGHT": "HAND_RIGHT"}
    src, dst = np.zeros(J, int), np.zeros(J, int)
    for j, name in enumerate(K4ABT32.joint_names):
        if name == "HEAD" or name in _FACE:
            src[j], dst[j] = _I["NECK"], _I["HEAD"]
        elif name in prefer:
            src[j], dst[j] = j, _I[prefer[name]]
        elif j in children:
            src[j], dst[j] = j, children[j][0]
        else:  # leaf: continue the parent bone
            src[j], dst[j] = K4ABT32.parents[j], j
    return src, dst


_X_FROM, _X_TO = _bone_targets()
_LATERAL_BONE = np.array([n.startswith("CLAVICLE") for n in K4ABT32.joint_names])


def _joint_radius_fraction() -> np.ndarray:
    """(J,) how deep inside its own body mesh each joint sits, as a fraction of height."""
    r = np.zeros(J)
    for a, b, dims in zip(_SEG_A, _SEG_B, _SEG_DIMS, strict=True):
        rad = dims[:2].max()
        r[a] = max(r[a], rad)
        r[b] = max(r[b], rad)
    head = _SEG_DIMS[3, :2].max()
    for n in _FACE + ["HEAD"]:
        r[_I[n]] = head
    for n in ("SPINE_NAVEL", "SPINE_CHEST", "CLAVICLE_LEFT", "CLAVICLE_RIGHT", "HIP_LEFT",
              "HIP_RIGHT"):
        r[_I[n]] = _SEG_DIMS[0, :2].max()
    return r


JOINT_RADIUS_FRACTION = _joint_radius_fraction()


@dataclass
class BodyShapes:
    """Proportions of P people: `height_mm` (P,), `lengths` name -> (P,) mm, `width` (P,)."""

    height_mm: np.ndarray
    lengths: dict[str, np.ndarray]
    width: np.ndarray  # girth multiplier for the mesh radii

    @classmethod
    def draw(cls, heights_mm, rng: np.random.Generator) -> BodyShapes:
        """Heights (P,) with None entries drawn from the seed; bone lengths vary +-3 % each."""
        h = np.array([rng.normal(1720.0, 80.0) if v is None else v for v in heights_mm], float)
        h = np.clip(h, 1450.0, 2000.0)
        lengths = {k: f * h * rng.normal(1.0, 0.03, len(h)) for k, f in PROPORTIONS.items()}
        return cls(h, lengths, np.clip(rng.normal(1.0, 0.07, len(h)), 0.85, 1.2))

    @property
    def stride_mm(self) -> np.ndarray:
        return STRIDE_PER_HEIGHT * self.height_mm

    @property
    def joint_radius_mm(self) -> np.ndarray:
        """(P, J) depth of each joint inside its own mesh."""
        return JOINT_RADIUS_FRACTION[None, :] * (self.height_mm * self.width)[:, None]


def _d(a):
    return np.radians(a)


def pose(state: CrowdState, shapes: BodyShapes) -> np.ndarray:
    """World joint positions (P, J, 3) mm for everyone in `state`."""
    L = shapes.lengths
    P = len(state.xy_mm)
    phi, a = state.phase_rad, state.gait_amp
    ex = state.posture  # None keeps the walking model exactly as it was
    local = np.zeros((P, J, 3))  # (forward, left, up) relative to the floor point under the pelvis

    def setj(name, v):
        local[:, _I[name]] = v

    def col(x):  # (P,) -> (P, 1)
        return np.asarray(x, float)[:, None]

    F, Lf, U = np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([0, 0, 1.0])
    sway = 20.0 * a * np.sin(phi)
    pelvis = col(sway) * Lf
    twist_p = -_d(5.0) * a * np.sin(phi)
    for k, (side, s, leg_phase) in enumerate((("LEFT", 1.0, phi), ("RIGHT", -1.0, phi + np.pi))):
        theta = _d(25.0) * a * np.sin(leg_phase)
        knee_flex = _d(4.0) + a * _d(55.0) * np.maximum(0.0, np.cos(leg_phase + 0.35)) ** 2
        if ex is not None:
            theta = theta + ex.hip_flex[:, k]
            knee_flex = knee_flex + ex.knee_flex[:, k]
        foot_pitch = _d(20.0) + a * _d(25.0) * np.maximum(0.0, -np.sin(leg_phase)) ** 2
        lat = L["hip_lat"] * s
        hip = pelvis + col(-lat * np.sin(twist_p)) * F + col(lat * np.cos(twist_p)) * Lf \
            - col(L["hip_drop"]) * U
        knee = hip + col(L["thigh"]) * _sagittal(theta, s * _d(2.0))
        ankle = knee + col(L["shin"]) * _sagittal(theta - knee_flex, s * _d(2.0))
        foot = ankle + col(L["foot"]) * np.stack(
            [np.cos(foot_pitch), np.zeros(P), -np.sin(foot_pitch)], axis=1)
        setj(f"HIP_{side}", hip)
        setj(f"KNEE_{side}", knee)
        setj(f"ANKLE_{side}", ankle)
        setj(f"FOOT_{side}", foot)
    setj("PELVIS", pelvis)

    lean = _d(2.0) + _d(5.0) * a
    if ex is not None:
        lean = lean + ex.trunk_lean
    up_c = np.stack([np.sin(lean), np.zeros(P), np.cos(lean)], axis=1)
    fwd_c = np.stack([np.cos(lean), np.zeros(P), -np.sin(lean)], axis=1)
    twist_s = _d(4.0) * a * np.sin(phi)
    fwd_t = col(np.cos(twist_s)) * fwd_c + col(np.sin(twist_s)) * Lf
    left_t = col(-np.sin(twist_s)) * fwd_c + col(np.cos(twist_s)) * Lf
    navel = pelvis + col(L["navel"]) * up_c
    chest = navel + col(L["chest"]) * up_c
    neck = chest + col(L["neck"]) * up_c
    head = neck + col(L["head"]) * U
    setj("SPINE_NAVEL", navel)
    setj("SPINE_CHEST", chest)
    setj("NECK", neck)
    setj("HEAD", head)
    H = col(shapes.height_mm)
    setj("NOSE", head + H * (0.055 * F - 0.010 * U))
    for side, s in (("LEFT", 1.0), ("RIGHT", -1.0)):
        setj(f"EYE_{side}", head + H * (0.045 * F + s * 0.018 * Lf + 0.012 * U))
        setj(f"EAR_{side}", head + H * (-0.005 * F + s * 0.045 * Lf))

    for k, (side, s, arm_phase) in enumerate((("LEFT", 1.0, phi + np.pi), ("RIGHT", -1.0, phi))):
        swing = np.sin(arm_phase)
        alpha = _d(20.0) * a * swing
        beta = _d(10.0) + a * (_d(10.0) + _d(20.0) * np.maximum(0.0, swing))
        clav = chest + col(s * L["clav_lat"]) * left_t + col(L["clav_up"]) * up_c
        shoulder = chest + col(s * L["shoulder_lat"]) * left_t + col(L["shoulder_up"]) * up_c

        if ex is None:
            elbow = shoulder + col(L["upper_arm"]) * _arm_dir(alpha, s, fwd_t, left_t, up_c)
            d_fore = _arm_dir(alpha + beta, s, fwd_t, left_t, up_c)
        else:
            alpha = alpha + ex.arm_flex[:, k]
            beta = beta + ex.elbow_flex[:, k]
            abduct = col(_d(7.0) + ex.arm_abduct[:, k])
            elbow = shoulder + col(L["upper_arm"]) * _arm_dir(alpha, s, fwd_t, left_t, up_c,
                                                              abduct)
            d_fore = _arm_dir(alpha + beta, s, fwd_t, left_t, up_c, abduct)
        wrist = elbow + col(L["forearm"]) * d_fore
        hand = wrist + col(L["hand"]) * d_fore
        thumb_dir = d_fore + 0.6 * fwd_t - 0.3 * s * left_t
        thumb_dir /= np.linalg.norm(thumb_dir, axis=1, keepdims=True)
        setj(f"CLAVICLE_{side}", clav)
        setj(f"SHOULDER_{side}", shoulder)
        setj(f"ELBOW_{side}", elbow)
        setj(f"WRIST_{side}", wrist)
        setj(f"HAND_{side}", hand)
        setj(f"HANDTIP_{side}", hand + col(L["handtip"]) * d_fore)
        setj(f"THUMB_{side}", wrist + col(L["thumb"]) * thumb_dir)

    if ex is not None:  # planted feet stay over the floor point; the hips move instead
        ankles_f = local[:, [_I["ANKLE_LEFT"], _I["ANKLE_RIGHT"]], 0]
        local[:, :, 0] -= np.sum(ex.plant * ankles_f, axis=1)[:, None]
    # Stand on the floor: the lower ankle at ankle height, no toe below a few mm.
    ankles = local[:, [_I["ANKLE_LEFT"], _I["ANKLE_RIGHT"]], 2].min(axis=1)
    toes = local[:, [_I["FOOT_LEFT"], _I["FOOT_RIGHT"]], 2].min(axis=1)
    lift = np.maximum(L["ankle_h"] - ankles, 0.01 * shapes.height_mm - toes)
    local[:, :, 2] += lift[:, None]
    f, left = body_axes(state.heading_rad)
    world = local[..., :1] * f[:, None] + local[..., 1:2] * left[:, None]
    world[..., 2] += local[..., 2]
    world[..., :2] += state.xy_mm[:, None, :]
    return world


def _arm_dir(angle, side, fwd, left, up, abduct=np.radians(7.0)) -> np.ndarray:
    """Unit arm direction flexed `angle` forward from hanging, abducted outwards (a scalar or
    (P, 1)), in the trunk's axes (P, 3) each."""
    c = np.cos(abduct)
    return ((np.sin(angle)[:, None] * c) * fwd + side * np.sin(abduct) * left
            - (np.cos(angle)[:, None] * c) * up)


def _sagittal(angle: np.ndarray, abduct: float) -> np.ndarray:
    """Unit limb direction flexed `angle` forward from straight down, abducted sideways."""
    c = np.cos(abduct)
    return np.stack([np.sin(angle) * c, np.full_like(angle, np.sin(abduct)), -np.cos(angle) * c],
                    axis=1)


def body_axes(heading_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World forward and left unit vectors (P, 3) of bodies facing `heading_rad`."""
    c, s = np.cos(heading_rad), np.sin(heading_rad)
    z = np.zeros_like(c)
    return np.stack([c, s, z], axis=1), np.stack([-s, c, z], axis=1)


def joint_frames(positions_mm: np.ndarray, heading_rad: np.ndarray) -> np.ndarray:
    """Joint axes (P, J, 3, 3) in world, columns X, Y, Z, consistent with the bones (see top)."""
    f, left = body_axes(heading_rad)
    x = positions_mm[:, _X_TO] - positions_mm[:, _X_FROM]
    x /= np.maximum(np.linalg.norm(x, axis=2, keepdims=True), 1e-9)
    ref = np.where(_LATERAL_BONE[None, :, None], f[:, None], left[:, None])
    z = ref - np.sum(ref * x, axis=2, keepdims=True) * x
    zn = np.linalg.norm(z, axis=2, keepdims=True)
    # A bone along the reference (never in the gait, but be safe): fall back to up x X.
    up = np.array([0.0, 0.0, 1.0])
    alt = np.cross(np.broadcast_to(up, x.shape), x)
    z = np.where(zn > 1e-3, z / np.maximum(zn, 1e-9), alt / np.maximum(
        np.linalg.norm(alt, axis=2, keepdims=True), 1e-9))
    y = np.cross(z, x)
    sign = np.where(_RIGHT, -1.0, 1.0)[None, :, None]
    return np.stack([x * sign, y, z * sign], axis=3)


_FACE = np.array([_I[n] for n in ("NOSE", "EYE_LEFT", "EYE_RIGHT", "EAR_LEFT", "EAR_RIGHT")])


def mirrored(positions_mm: np.ndarray, heading_rad: np.ndarray):
    """What a front/back confused tracker sees: left/right labels swapped and the body taken to
    face the other way, face included. Real k4abt fits a body facing the camera to a person seen
    from behind, so it puts the nose and eyes on the camera's side of the head too: a flip is
    never given away by a face pointing against the torso. The face joints are reflected through
    the head's frontal plane. Returns positions (P, J, 3) and joint frames (P, J, 3, 3)."""
    pos = positions_mm[:, K4ABT32.mirror].copy()
    f, _ = body_axes(heading_rad)
    head = pos[:, _I["HEAD"]][:, None]
    ahead = np.sum((pos[:, _FACE] - head) * f[:, None], axis=2, keepdims=True)
    pos[:, _FACE] -= 2 * ahead * f[:, None]
    return pos, joint_frames(pos, heading_rad + np.pi)


def meshes(positions_mm: np.ndarray, heading_rad: np.ndarray, shapes: BodyShapes):
    """Per person a triangle mesh of capped elliptic prisms around the bones.

    Returns vertices (P, V, 3) float32 and triangles (T, 3) uint32 shared by everyone.
    """
    P = len(positions_mm)
    n = PRISM_SIDES
    f, left = body_axes(heading_rad)
    H = shapes.height_mm[:, None]
    a = positions_mm[:, _SEG_A]
    b = positions_mm[:, _SEG_B]
    u = b - a
    u /= np.maximum(np.linalg.norm(u, axis=2, keepdims=True), 1e-9)
    a = a - u * (_SEG_DIMS[:, 2] * H)[..., None]
    b = b + u * (_SEG_DIMS[:, 3] * H)[..., None]
    ref = np.broadcast_to(left[:, None], u.shape)
    ref = np.where(np.abs(np.sum(ref * u, axis=2, keepdims=True)) > 0.9, f[:, None], ref)
    e1 = ref - np.sum(ref * u, axis=2, keepdims=True) * u
    e1 /= np.linalg.norm(e1, axis=2, keepdims=True)
    e2 = np.cross(u, e1)
    girth = (H * shapes.width[:, None])[..., None]
    r1 = _SEG_DIMS[:, 0][None, :, None] * girth  # (P, S, 1)
    r2 = _SEG_DIMS[:, 1][None, :, None] * girth
    ang = 2 * np.pi * np.arange(n) / n
    ring = (r1[..., None] * np.cos(ang) * e1[..., None]
            + r2[..., None] * np.sin(ang) * e2[..., None])  # (P, S, 3, n)
    ring = np.moveaxis(ring, 3, 2)  # (P, S, n, 3)
    verts = np.concatenate([a[:, :, None] + ring, b[:, :, None] + ring, a[:, :, None],
                            b[:, :, None]], axis=2)  # (P, S, 2n + 2, 3)
    S = len(SEGMENTS)
    verts = verts.reshape(P, S * (2 * n + 2), 3).astype(np.float32)
    return verts, _prism_triangles(S, n)


def _prism_triangles(S: int, n: int) -> np.ndarray:
    i = np.arange(n)
    j = (i + 1) % n
    ca, cb = 2 * n, 2 * n + 1
    side = np.concatenate([np.stack([i, j, n + j], 1), np.stack([i, n + j, n + i], 1)])
    caps = np.concatenate([np.stack([np.full(n, ca), j, i], 1),
                           np.stack([np.full(n, cb), n + i, n + j], 1)])
    one = np.concatenate([side, caps])
    offsets = (np.arange(S) * (2 * n + 2))[:, None, None]
    return (one[None] + offsets).reshape(-1, 3).astype(np.uint32)
