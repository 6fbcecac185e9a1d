"""BVH (animation's skeleton + motion format) through bvhio: one file per person.

Skeleton: every k4abt joint under its own name (PELVIS the root, the k4abt parents as the
hierarchy; the leaves HANDTIP, THUMB, FOOT, NOSE, EYE, EAR carry an End Site), each bone as
long as that person's median fused bone (fixed lengths: a BVH skeleton cannot stretch), in mm
and the fused world's axes. Rest pose: a T-pose standing along the world's up (the fused
header's `"up"`, else the person's median pelvis-to-chest direction), facing the horizontal
world axis nearest to +x; the bones that fan out from one joint (pelvis to hips and spine,
chest to neck and clavicles, wrist to hand and thumb, head to face) keep the person's median
arrangement, so that one rotation fits them all.

Motion: one BVH frame per grid frame in which the person appears (a gap is skipped, not held:
Frame Time is the grid's period, so a player shows the person's frames back to back; the time
of each frame is in the CSV/TRC/C3D exports). The root's position channels are the fused
pelvis; every joint's rotation is solved from the fused positions, root first: a joint with one
child turns its bone onto the line from the joint (where the skeleton put it) to the child's
fused position, by the smallest turn from its parent's orientation (positions say nothing of the
twist about a bone, so it follows the parent); a joint with several children takes the rotation
that best fits all of them (Kabsch). Leaves keep their parent's orientation. The fused joint
orientations are not used: the sensors' orientations scatter by ~12 degrees between sensors and
are often turned about the bone, while the positions are what fusion averaged best. Euler order
ZXY (intrinsic), as written by bvhio.
"""

from __future__ import annotations

import numpy as np

from kinfuse.bridges.atomic import atomic_path
from kinfuse.bridges.tracks import Grid, Person
from kinfuse.errors import DependencyError
from kinfuse.geometry import matrix_to_quat
from kinfuse.skeleton import Confidence, JointSet

# T-pose bone directions in the body frame (x forward, y left, z up) for the k4abt chains;
# bones from a joint with several children take the person's median instead (module doc).
_T_POSE = {
    "SPINE_CHEST": (0, 0, 1), "HEAD": (0, 0, 1),
    "SHOULDER_LEFT": (0, 1, 0), "ELBOW_LEFT": (0, 1, 0), "WRIST_LEFT": (0, 1, 0),
    "HANDTIP_LEFT": (0, 1, 0),
    "SHOULDER_RIGHT": (0, -1, 0), "ELBOW_RIGHT": (0, -1, 0), "WRIST_RIGHT": (0, -1, 0),
    "HANDTIP_RIGHT": (0, -1, 0),
    "KNEE_LEFT": (0, 0, -1), "ANKLE_LEFT": (0, 0, -1), "FOOT_LEFT": (1, 0, 0),
    "KNEE_RIGHT": (0, 0, -1), "ANKLE_RIGHT": (0, 0, -1), "FOOT_RIGHT": (1, 0, 0),
}
# The joints an animation is judged by (the issue's list): the hands' and face's small bones weigh
# less in the fit, so that they do not pull the arms and head off them.
MAIN_JOINTS = ("PELVIS", "SPINE_NAVEL", "SPINE_CHEST", "NECK", "HEAD", "CLAVICLE_LEFT",
               "CLAVICLE_RIGHT", "SHOULDER_LEFT", "ELBOW_LEFT", "WRIST_LEFT", "SHOULDER_RIGHT",
               "ELBOW_RIGHT", "WRIST_RIGHT", "HIP_LEFT", "KNEE_LEFT", "ANKLE_LEFT", "HIP_RIGHT",
               "KNEE_RIGHT", "ANKLE_RIGHT")
EXTREMITY_WEIGHT = 0.25
SWEEPS = 4  # block coordinate descent rounds after the first solve (solve(); benchmarks/RESULTS.md)
END_SITE_MM = 50.0  # the leaves' End Site: a short stub along their bone, for drawing only


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.divide(v, n, out=np.zeros_like(v), where=n > 1e-9)


def _children(js: JointSet) -> list[list[int]]:
    kids: list[list[int]] = [[] for _ in range(js.n_joints)]
    for c, p in enumerate(js.parents.tolist()):
        if p >= 0:
            kids[p].append(c)
    return kids


def _body_frames(pos: np.ndarray, js: JointSet, up: np.ndarray | None) -> np.ndarray:
    """(n, 3, 3) world-from-body rotations per frame: columns forward, left, up."""
    i = js.index
    spine = _unit(pos[:, i("SPINE_CHEST")] - pos[:, i("PELVIS")])
    u = spine if up is None else np.broadcast_to(up, spine.shape)
    side = (pos[:, i("HIP_LEFT")] - pos[:, i("HIP_RIGHT")]
            + pos[:, i("SHOULDER_LEFT")] - pos[:, i("SHOULDER_RIGHT")])
    left = _unit(side - np.sum(side * u, -1, keepdims=True) * u)
    fwd = np.cross(left, u)
    return np.stack([fwd, left, u], axis=-1)


def _world_axes(up: np.ndarray) -> np.ndarray:
    """World-from-body rotation of the rest pose: up as given, forward the horizontal world
    axis nearest to +x (then +y), left = up x forward."""
    for axis in np.eye(3):
        fwd = axis - (axis @ up) * up
        if np.linalg.norm(fwd) > 0.5:
            break
    fwd = _unit(fwd)
    return np.stack([fwd, np.cross(up, fwd), up], axis=-1)


def rest_offsets(person: Person, js: JointSet, up: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Each joint's offset from its parent in the rest pose (J, 3) world mm (the root's zero),
    and the median bone lengths (J,) (the root's zero)."""
    pos = person.positions_mm
    seen = person.confidence > Confidence.NONE
    parents = js.parents
    kids = _children(js)
    lengths = np.zeros(js.n_joints)
    B = _body_frames(pos, js, up)
    world_up = up if up is not None else _unit(np.median(B[:, :, 2], axis=0))
    R0 = _world_axes(world_up)
    offsets = np.zeros((js.n_joints, 3))
    for c in range(js.n_joints):
        p = parents[c]
        if p < 0:
            continue
        bone = pos[:, c] - pos[:, p]
        both = seen[:, c] & seen[:, p]
        use = both if both.sum() >= max(3, len(both) // 10) else np.ones(len(both), bool)
        lengths[c] = float(np.median(np.linalg.norm(bone[use], axis=1)))
        name = js.joint_names[c]
        if len(kids[p]) == 1 and name in _T_POSE:
            d = np.array(_T_POSE[name], float)
        else:  # the person's median, in their body frame
            local = np.einsum("nji,nj->ni", B[use], bone[use])
            d = _unit(np.median(local, axis=0))
            if not np.any(d):
                d = np.array([0.0, 0.0, 1.0])
        offsets[c] = R0 @ (d * lengths[c])
    return offsets, lengths


def _swing(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(n, 3, 3): the smallest rotations taking unit vectors a onto unit vectors b (identity
    where b is zero)."""
    axis = np.cross(a, b)
    s = np.linalg.norm(axis, axis=1)
    c = np.sum(a * b, axis=1)
    k = np.divide(axis, s[:, None], out=np.zeros_like(axis), where=s[:, None] > 1e-12)
    opposite = (s <= 1e-12) & (c < 0)
    if opposite.any():  # half a turn about any axis perpendicular to a
        helper = np.where(np.abs(a[opposite, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])
        k[opposite] = _unit(np.cross(a[opposite], helper))
    angle = np.arctan2(s, c)
    K = np.zeros((len(a), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    sin, cos = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    R = np.eye(3) + sin * K + (1 - cos) * (K @ K)
    R[np.linalg.norm(b, axis=1) < 1e-9] = np.eye(3)
    return R


def _fit(src: np.ndarray, dst: np.ndarray, w: np.ndarray) -> np.ndarray:
    """(n, 3, 3) rotations R minimising sum w |R src_k - dst_nk|^2 (src (k, 3), dst (n, k, 3))."""
    H = np.einsum("k,ki,nkj->nij", w, src, dst)  # sum w src dst^T
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.transpose(Vt, (0, 2, 1)) @ np.transpose(U, (0, 2, 1))))
    D = np.zeros((len(H), 3, 3))
    D[:, 0, 0] = D[:, 1, 1] = 1.0
    D[:, 2, 2] = np.where(d == 0, 1.0, d)
    return np.transpose(Vt, (0, 2, 1)) @ D @ np.transpose(U, (0, 2, 1))


def solve(person: Person, js: JointSet, up: np.ndarray | None):
    """The skeleton and motion of one person: (offsets (J, 3), global rotations (n, J, 3, 3),
    forward-kinematics positions (n, J, 3)), all world mm."""
    offsets, _ = rest_offsets(person, js, up)
    pos = person.positions_mm
    n, J = pos.shape[:2]
    parents = js.parents
    kids = _children(js)
    G = np.zeros((n, J, 3, 3))
    q = np.zeros((n, J, 3))
    root = js.pelvis_index
    q[:, root] = pos[:, root]
    for j in range(J):  # k4abt order lists every parent before its children
        p = parents[j]
        parent_G = np.broadcast_to(np.eye(3), (n, 3, 3)) if p < 0 else G[:, p]
        if p >= 0:
            q[:, j] = q[:, p] + np.einsum("nij,j->ni", parent_G, offsets[j])
        cs = kids[j]
        if not cs:
            G[:, j] = parent_G
        elif len(cs) == 1:
            c = cs[0]
            a = _unit(np.einsum("nij,j->ni", parent_G, offsets[c]))
            b = _unit(pos[:, c] - q[:, j])
            G[:, j] = _swing(a, b) @ parent_G
        else:
            dst = pos[:, cs] - q[:, j][:, None]
            w = np.ones(len(cs))
            G[:, j] = _fit(offsets[cs], dst, w)
    subtrees = _subtrees(js)
    weights = np.array([1.0 if n in MAIN_JOINTS else EXTREMITY_WEIGHT for n in js.joint_names])
    for _ in range(SWEEPS):
        for j in range(J):
            below = subtrees[j]
            if not below:
                continue
            u = q[:, below] - q[:, j][:, None]
            v = pos[:, below] - q[:, j][:, None]
            dR = _fit_batch(u * weights[below][None, :, None], v)
            G[:, [j, *below]] = dR[:, None] @ G[:, [j, *below]]
            q[:, below] = q[:, j][:, None] + np.einsum("nij,nkj->nki", dR, u)
    return offsets, G, q


def _subtrees(js: JointSet) -> list[list[int]]:
    """Every joint's descendants (k4abt order)."""
    out: list[list[int]] = [[] for _ in range(js.n_joints)]
    for c in range(js.n_joints):
        p = js.parents[c]
        while p >= 0:
            out[p].append(c)
            p = js.parents[p]
    return out


def _fit_batch(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(n, 3, 3) rotations R minimising sum_k |R u_nk - v_nk|^2 (u, v (n, k, 3))."""
    H = np.einsum("nki,nkj->nij", u, v)
    U, _, Vt = np.linalg.svd(H)
    V, Ut = np.transpose(Vt, (0, 2, 1)), np.transpose(U, (0, 2, 1))
    d = np.sign(np.linalg.det(V @ Ut))
    D = np.zeros((len(H), 3, 3))
    D[:, 0, 0] = D[:, 1, 1] = 1.0
    D[:, 2, 2] = np.where(d == 0, 1.0, d)
    return V @ D @ Ut


def write_bvh(grid: Grid, person: Person, path: str) -> dict:
    """One person's BVH at `path` (atomically); returns {"frames", "fk_error_mm" (n, J)}."""
    try:
        import glm
        from bvhio.lib.bvh import BvhContainer, BvhJoint
        from bvhio.lib.Parser import writeBvh
        from SpatialTransform import Pose
    except ImportError:
        raise DependencyError("BVH export needs bvhio: pip install 'kinfuse[bridges]'") from None
    js = grid.joint_set
    from kinfuse.fuse.up import up_from_world

    up = up_from_world(grid.header.get("world"))
    offsets, G, q = solve(person, js, up)
    n, J = G.shape[:2]
    parents = js.parents
    local = G.copy()
    for j in range(J):
        if parents[j] >= 0:
            local[:, j] = np.transpose(G[:, parents[j]], (0, 2, 1)) @ G[:, j]
    quats = matrix_to_quat(local)
    kids = _children(js)
    root = js.pelvis_index
    joints = []
    for j in range(J):
        b = BvhJoint(js.joint_names[j], glm.vec3(*offsets[j].tolist()))
        b.Channels = (["Xposition", "Yposition", "Zposition"] if j == root else []) + [
            "Zrotation", "Xrotation", "Yrotation"]
        if not kids[j]:
            b.EndSite = glm.vec3(*(_unit(offsets[j]) * END_SITE_MM).tolist())
        pelvis = person.positions_mm[:, root].tolist()
        b.Keyframes = [Pose(glm.vec3(*(pelvis[f] if j == root else (0.0, 0.0, 0.0))),
                            glm.quat(*quats[f, j].tolist())) for f in range(n)]
        joints.append(b)
    for j in range(J):
        if parents[j] >= 0:
            joints[parents[j]].Children.append(joints[j])
    container = BvhContainer(joints[root], n, 1.0 / grid.rate_hz)
    with atomic_path(path) as tmp:
        writeBvh(tmp, container, percision=6)
    return {"frames": n, "fk_error_mm": np.linalg.norm(q - person.positions_mm, axis=2)}
