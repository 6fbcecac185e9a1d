"""Rigid transforms, quaternions, Kabsch and rotation averaging."""

from __future__ import annotations

import numpy as np
import pytest

from kinfuse.geometry import (
    apply_transform,
    invert_transform,
    is_rigid,
    kabsch,
    make_transform,
    matrix_to_quat,
    project_to_rotation,
    quat_multiply,
    quat_normalize,
    quat_slerp,
    quat_to_matrix,
    rotation_angle_deg,
    rotation_chordal_mean,
    transform_error,
)


def random_quats(rng, n):
    return quat_normalize(rng.normal(size=(n, 4)))


def axis_angle(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    half = np.radians(deg) / 2
    return np.concatenate([[np.cos(half)], np.sin(half) * axis])


def angle_between(a, b):
    """Rotation angle in degrees between unit quaternions (sign-insensitive)."""
    return np.degrees(2 * np.arccos(np.clip(np.abs(np.sum(a * b, axis=-1)), 0, 1)))


@pytest.fixture
def rng():
    return np.random.default_rng(42)


def test_kabsch_recovers_a_known_transform_with_noise(rng):
    R = quat_to_matrix(random_quats(rng, 1)[0])
    T_true = make_transform(R, [1200.0, -300.0, 2500.0])
    src = rng.uniform(-1000, 1000, (60, 3))
    dst = apply_transform(T_true, src) + rng.normal(0, 2.0, src.shape)  # 2 mm noise
    T = kabsch(src, dst)
    rot_err, trans_err = transform_error(T, T_true)
    assert is_rigid(T)
    assert rot_err < 0.3 and trans_err < 3.0
    exact = kabsch(src, apply_transform(T_true, src))
    np.testing.assert_allclose(exact, T_true, atol=1e-8)


def test_kabsch_weights_ignore_outliers_and_never_reflect(rng):
    T_true = make_transform(quat_to_matrix(axis_angle([0, 1, 0], 70)), [10, 20, 30])
    src = rng.uniform(-500, 500, (20, 3))
    dst = apply_transform(T_true, src)
    dst[:3] += 5000  # gross outliers, weight 0
    w = np.ones(20)
    w[:3] = 0
    np.testing.assert_allclose(kabsch(src, dst, w), T_true, atol=1e-8)
    mirrored = src * [-1, 1, 1]  # the best orthogonal fit is a reflection: must stay a rotation
    assert np.linalg.det(kabsch(src, mirrored)[:3, :3]) == pytest.approx(1.0)


def test_quaternion_matrix_round_trip(rng):
    q = random_quats(rng, 200)
    R = quat_to_matrix(q)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0)
    back = matrix_to_quat(R)
    assert (back[:, 0] >= 0).all()
    np.testing.assert_allclose(back, q * np.sign(q[:, :1]), atol=1e-9)
    np.testing.assert_allclose(quat_to_matrix(-q), R, atol=1e-12)  # q and -q: one rotation
    np.testing.assert_allclose(matrix_to_quat(R.reshape(20, 10, 3, 3)).shape, (20, 10, 4))


def test_quaternion_product_composes_rotations(rng):
    a, b = random_quats(rng, 50), random_quats(rng, 50)
    np.testing.assert_allclose(quat_to_matrix(quat_multiply(a, b)),
                               quat_to_matrix(a) @ quat_to_matrix(b), atol=1e-12)
    R = quat_to_matrix(axis_angle([0, 0, 1], 90))
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)  # right-handed, w first


def test_slerp_endpoints_and_midpoint(rng):
    a, b = random_quats(rng, 30), random_quats(rng, 30)
    np.testing.assert_allclose(quat_slerp(a, b, 0.0), a, atol=1e-12)
    np.testing.assert_allclose(quat_to_matrix(quat_slerp(a, b, 1.0)), quat_to_matrix(b),
                               atol=1e-9)
    mid = quat_slerp(a, b, 0.5)
    np.testing.assert_allclose(angle_between(a, mid), angle_between(mid, b), atol=1e-6)
    np.testing.assert_allclose(angle_between(a, mid), angle_between(a, b) / 2, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(mid, axis=-1), 1.0)
    near = quat_normalize(a + 1e-9)  # the small-angle branch
    np.testing.assert_allclose(quat_slerp(a, near, 0.3), a, atol=1e-8)


def test_chordal_mean_of_symmetric_rotations(rng):
    R0 = quat_to_matrix(random_quats(rng, 1)[0])
    Rs = np.stack([R0 @ quat_to_matrix(axis_angle(ax, s * 20)) for ax in np.eye(3)
                   for s in (-1, 1)])
    np.testing.assert_allclose(rotation_chordal_mean(Rs), R0, atol=1e-12)
    w = np.array([0, 0, 0, 1.0, 0, 0])
    np.testing.assert_allclose(rotation_chordal_mean(Rs, w), Rs[3], atol=1e-12)
    assert is_rigid(make_transform(rotation_chordal_mean(Rs), np.zeros(3)))


def test_project_to_rotation_and_angles(rng):
    R = quat_to_matrix(axis_angle([1, 0, 0], 30))
    noisy = R + rng.normal(0, 0.01, (3, 3))
    P = project_to_rotation(noisy)
    assert np.linalg.det(P) == pytest.approx(1.0)
    assert rotation_angle_deg(P.T @ R) < 2.0
    assert np.linalg.det(project_to_rotation(np.diag([1.0, 1.0, -1.0]))) == pytest.approx(1.0)
    assert rotation_angle_deg(R) == pytest.approx(30.0)
    T1 = make_transform(R, [0, 0, 0])
    T2 = make_transform(np.eye(3), [3, 4, 0])
    assert transform_error(T1, T2) == pytest.approx((30.0, 5.0))


def test_transforms_invert_and_apply_over_leading_axes(rng):
    T = make_transform(quat_to_matrix(random_quats(rng, 1)[0]), [5, -7, 900])
    np.testing.assert_allclose(invert_transform(T) @ T, np.eye(4), atol=1e-12)
    pts = rng.normal(0, 500, (4, 32, 3))  # (N, J, 3) like a frame's bodies
    out = apply_transform(T, pts)
    assert out.shape == pts.shape
    np.testing.assert_allclose(apply_transform(invert_transform(T), out), pts, atol=1e-9)
    np.testing.assert_allclose(out[2, 7], T[:3, :3] @ pts[2, 7] + T[:3, 3])


def test_is_rigid_rejects_what_is_not_a_pose():
    R = quat_to_matrix(axis_angle([0, 1, 1], 33))
    assert is_rigid(make_transform(R, [1, 2, 3]))
    assert is_rigid(make_transform(R + 1e-6, [1, 2, 3]))  # within tolerance
    assert not is_rigid(make_transform(1.01 * R, [0, 0, 0]))  # scaled
    assert not is_rigid(make_transform(R @ np.diag([1, 1, -1]), [0, 0, 0]))  # reflection
    sheared = make_transform(R, [0, 0, 0])
    sheared[0, 1] += 0.05
    assert not is_rigid(sheared)
    bottom = np.eye(4)
    bottom[3, 0] = 1
    assert not is_rigid(bottom)
    nan = np.eye(4)
    nan[0, 3] = np.nan
    assert not is_rigid(nan)
    assert not is_rigid(np.eye(3))


def test_slerp_and_normalize_short_paths_give_the_general_numbers(rng):
    """Without a small angle or a zero quaternion, quat_slerp and quat_normalize skip their
    np.where branches: the same bits as the branches give (elementwise, the same operations)."""
    a = quat_normalize(rng.normal(size=(6, 32, 4)))
    b = quat_normalize(rng.normal(size=(6, 32, 4)))
    t = np.asarray(0.37)[..., None]
    dot = np.abs(np.sum(a * b, axis=-1, keepdims=True))
    b_ = np.where(np.sum(a * b, axis=-1, keepdims=True) < 0, -b, b)
    theta = np.arccos(np.clip(dot, -1, 1))
    sin = np.sin(theta)
    small = sin < 1e-6
    wa = np.where(small, 1 - t, np.sin((1 - t) * theta) / np.where(small, 1, sin))
    wb = np.where(small, t, np.sin(t * theta) / np.where(small, 1, sin))
    q = wa * a + wb * b_
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    general = np.divide(q, n, out=np.tile([1.0, 0, 0, 0], q.shape[:-1] + (1,)), where=n > 0)
    assert np.array_equal(quat_slerp(a, b, 0.37), general)
    zero = np.zeros((2, 4))
    assert np.array_equal(quat_normalize(zero), [[1.0, 0, 0, 0]] * 2)  # the identity fill
