"""Rigid transforms, quaternions (w, x, y, z), Kabsch/Umeyama, rotation averaging, and the
small SE(3) algebra of the pose graph and the plane fits: the one place for each of these.

Everything is vectorised over leading axes; transforms are 4x4 with translation in mm.
Rotation vectors go through scipy's Rotation (imported where used: scipy.spatial costs ~0.7 s of
start-up); matrix_to_quat, quat_to_matrix and quat_multiply stay numpy: fuse needs them without
paying that import, and per joint on hot paths Rotation's object construction costs more.
"""

from __future__ import annotations

import numpy as np


def make_transform(rotation: np.ndarray, translation) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rotation
    T[:3, 3] = translation
    return T


def invert_transform(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    return make_transform(R.T, -R.T @ t)


def apply_transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to points of shape (..., 3)."""
    return points @ T[:3, :3].T + T[:3, 3]


def is_rigid(T: np.ndarray, tol: float = 1e-4) -> bool:
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    if np.abs(R).max() > 1.0 + tol:  # no orthonormal entry is; and R @ R.T would overflow
        return False
    return (
        np.allclose(R @ R.T, np.eye(3), atol=tol)
        and abs(np.linalg.det(R) - 1.0) < tol
        and np.allclose(T[3], [0, 0, 0, 1], atol=tol)
    )


# --- quaternions, (..., 4) arrays in w, x, y, z order -------------------------------------------


def quat_normalize(q: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if q.dtype == np.float64 and (n > 0).all():  # the usual case: q / n as below, without
        return np.divide(q, n)  # making the identity fill
    return np.divide(q, n, out=np.tile([1.0, 0, 0, 0], q.shape[:-1] + (1,)), where=n > 0)


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = np.moveaxis(quat_normalize(q), -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) to unit quaternions (..., 4) with w >= 0.

    numpy, not scipy's Rotation: fuse calls it once per run (the sensor poses), and importing
    scipy.spatial costs ~0.7 s of a short fuse's start-up. The same method as Rotation's
    from_matrix: the nearest rotation first (SVD: extrinsics files hold rounded, slightly
    non-orthonormal matrices), then per matrix the largest of 4w^2, 4x^2, 4y^2, 4z^2 (from the
    trace and diagonal) gives that component stably, the rest come from the off-diagonal sums
    and differences, and the result is normalised."""
    R = np.asarray(R, dtype=float)
    U, _, Vt = np.linalg.svd(R.reshape(-1, 3, 3))
    U[:, :, 2] *= np.sign(np.linalg.det(U @ Vt))[:, None]  # a proper rotation
    M = U @ Vt
    m = M.reshape(-1, 9).T  # m[3 * row + col]
    trace = m[0] + m[4] + m[8]
    big = np.stack([trace, m[0], m[4], m[8]], 1).argmax(1)
    # each case's unnormalised (w, x, y, z), scaled by 4 * that component
    cases = np.stack([
        np.stack([1 + trace, m[7] - m[5], m[2] - m[6], m[3] - m[1]], 1),
        np.stack([m[7] - m[5], 1 + 2 * m[0] - trace, m[1] + m[3], m[2] + m[6]], 1),
        np.stack([m[2] - m[6], m[1] + m[3], 1 + 2 * m[4] - trace, m[5] + m[7]], 1),
        np.stack([m[3] - m[1], m[2] + m[6], m[5] + m[7], 1 + 2 * m[8] - trace], 1),
    ], 1)
    q = cases[np.arange(len(M)), big]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q.reshape(R.shape[:-2] + (4,))


def quat_slerp(a: np.ndarray, b: np.ndarray, t) -> np.ndarray:
    """Spherical interpolation from a (t=0) to b (t=1), shortest path, vectorised."""
    t = np.asarray(t, dtype=float)[..., None]
    dot = np.sum(a * b, axis=-1, keepdims=True)
    b = np.where(dot < 0, -b, b)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1, 1))
    sin = np.sin(theta)
    small = sin < 1e-6
    if not small.any():  # the usual case: the same numbers as the np.where below, fewer calls
        wa = np.sin((1 - t) * theta) / sin
        wb = np.sin(t * theta) / sin
    else:
        wa = np.where(small, 1 - t, np.sin((1 - t) * theta) / np.where(small, 1, sin))
        wb = np.where(small, t, np.sin(t * theta) / np.where(small, 1, sin))
    return quat_normalize(wa * a + wb * b)


# --- rigid alignment and rotation averaging ------------------------------------------------------


def kabsch(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Weighted least-squares rigid transform T (4x4) with dst ~ T(src). src, dst: (K, 3)."""
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=float)
    w = w / w.sum()
    mu_s, mu_d = w @ src, w @ dst
    H = (src - mu_s).T @ ((dst - mu_d) * w[:, None])
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return make_transform(R, mu_d - R @ mu_s)


def project_to_rotation(M: np.ndarray) -> np.ndarray:
    """The nearest rotation (Frobenius norm) to a 3x3 matrix."""
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def rotation_chordal_mean(Rs: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Chordal L2 mean of rotations (K, 3, 3) (Hartley et al. 2013): project the mean matrix."""
    w = np.ones(len(Rs)) if weights is None else np.asarray(weights, dtype=float)
    return project_to_rotation(np.tensordot(w / w.sum(), Rs, axes=1))


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Rotation angle of (..., 3, 3) matrices in degrees."""
    c = (np.trace(R, axis1=-2, axis2=-1) - 1) / 2
    return np.degrees(np.arccos(np.clip(c, -1, 1)))


def skew(v: np.ndarray) -> np.ndarray:
    """The cross-product matrix: skew(v) @ u == np.cross(v, u)."""
    v = np.asarray(v, dtype=float)
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def tangents(n: np.ndarray) -> np.ndarray:
    """(2, 3) orthonormal basis of the plane orthogonal to the unit vector n (right-handed)."""
    n = np.asarray(n, dtype=float)
    a = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
    a /= np.linalg.norm(a)
    return np.stack([a, np.cross(n, a)])


# --- SE(3) with the split perturbation [Exp(omega) | v] @ T (the pose graph's convention) --------


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """xi = (omega rad, v mm) -> [Exp(omega) | v]."""
    from scipy.spatial.transform import Rotation

    return make_transform(Rotation.from_rotvec(xi[:3]).as_matrix(), xi[3:6])


def se3_log(T: np.ndarray) -> np.ndarray:
    """The inverse of se3_exp: (rotation vector rad, translation mm)."""
    from scipy.spatial.transform import Rotation

    return np.concatenate([Rotation.from_matrix(T[:3, :3]).as_rotvec(), T[:3, 3]])


def adjoint(T: np.ndarray) -> np.ndarray:
    """Ad(T) for the split convention: T [Exp(w)|v] T^-1 = [Exp(R w) | R v + t x (R w)] to first
    order, i.e. a perturbation in T's source frame seen in its destination frame."""
    R, t = T[:3, :3], T[:3, 3]
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[3:, :3] = skew(t) @ R
    A[3:, 3:] = R
    return A


def move_information(info: np.ndarray, pivot_mm) -> np.ndarray:
    """6x6 information given about a pivot (xi_c = (omega, v at the pivot)) -> about the origin."""
    M = np.eye(6)
    M[3:, :3] = skew(np.asarray(pivot_mm, float))  # v = v_c + c x omega
    Mi = np.linalg.inv(M)
    return Mi.T @ info @ Mi


def transform_error(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(rotation error in degrees, translation error in mm) between two poses."""
    D = invert_transform(T_true) @ T_est
    return float(rotation_angle_deg(D[:3, :3])), float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]))
