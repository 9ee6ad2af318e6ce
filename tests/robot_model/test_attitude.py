"""Attitude math: quaternions, rotation matrices, MRPs (with the shadow set), Vicon Euler XYZ."""

from __future__ import annotations

import numpy as np
import pytest

from robot_model import (
    apply_mrp,
    body_deviation_angle,
    body_z,
    euler_xyz_to_quat,
    euler_xyz_to_quat1,
    euler_xyz_to_rotmat,
    mrp_error,
    mrp_shadow,
    mrp_to_quat,
    quat_canonical,
    quat_conj,
    quat_exp,
    quat_log,
    quat_mul,
    quat_normalize,
    quat_to_euler_xyz,
    quat_to_mrp,
    quat_to_rotmat,
    rotmat_to_quat,
    skew,
    tilt_angles,
)


def _quats(rng: np.random.Generator, n: int) -> np.ndarray:
    return quat_normalize(rng.normal(size=(n, 4)))


def _unit(rng: np.random.Generator, n: int) -> np.ndarray:
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _axis_angle(axis: np.ndarray, angle: float | np.ndarray) -> np.ndarray:
    a = np.asarray(angle, dtype=float)[..., None]
    return np.concatenate((np.cos(a / 2), np.sin(a / 2) * axis), axis=-1)


def _same_rotation(q1: np.ndarray, q2: np.ndarray, atol: float) -> None:
    np.testing.assert_allclose(quat_canonical(q1), quat_canonical(q2), atol=atol)
    np.testing.assert_allclose(quat_to_rotmat(q1), quat_to_rotmat(q2), atol=atol)


def test_quat_mul_identity_inverse_associativity(rng: np.random.Generator) -> None:
    a, b, c = _quats(rng, 100), _quats(rng, 100), _quats(rng, 100)
    ident = np.array([1.0, 0, 0, 0])
    np.testing.assert_allclose(quat_mul(a, ident), a, atol=1e-15)
    np.testing.assert_allclose(quat_mul(a, quat_conj(a)), np.tile(ident, (100, 1)), atol=1e-15)
    np.testing.assert_allclose(quat_mul(quat_mul(a, b), c), quat_mul(a, quat_mul(b, c)),
                               atol=1e-14)
    # Hamilton: i j = k
    i, j = np.array([0.0, 1, 0, 0]), np.array([0.0, 0, 1, 0])
    np.testing.assert_array_equal(quat_mul(i, j), [0, 0, 0, 1])


def test_rotmat_is_body_to_world_and_composes(rng: np.random.Generator) -> None:
    a, b = _quats(rng, 100), _quats(rng, 100)
    ra, rb = quat_to_rotmat(a), quat_to_rotmat(b)
    np.testing.assert_allclose(quat_to_rotmat(quat_mul(a, b)), ra @ rb, atol=1e-14)
    np.testing.assert_allclose(ra @ np.swapaxes(ra, -1, -2), np.broadcast_to(np.eye(3),
                               (100, 3, 3)), atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(ra), 1.0, atol=1e-14)
    # v_world = q ⊗ [0, v_body] ⊗ q*
    v = rng.normal(size=(100, 3))
    v4 = np.column_stack((np.zeros(100), v))
    rotated = quat_mul(quat_mul(a, v4), quat_conj(a))[:, 1:]
    np.testing.assert_allclose(np.einsum("nij,nj->ni", ra, v), rotated, atol=1e-14)
    # a positive rotation about world z maps body x to world y
    qz = _axis_angle(np.array([0.0, 0, 1]), np.pi / 2)
    np.testing.assert_allclose(quat_to_rotmat(qz) @ [1, 0, 0], [0, 1, 0], atol=1e-15)


@pytest.mark.parametrize("branch", [0, 1, 2, 3])
def test_rotmat_to_quat_each_shepperd_branch(rng: np.random.Generator, branch: int) -> None:
    # rotations near identity select w (branch 0); near 180 degrees about x, y, z select x, y, z
    n = 300
    if branch == 0:
        axes, angles = _unit(rng, n), rng.uniform(0, 2.0, n)
    else:
        axes = np.eye(3)[branch - 1] + 0.3 * rng.normal(size=(n, 3))
        axes /= np.linalg.norm(axes, axis=1, keepdims=True)
        angles = rng.uniform(np.pi - 0.5, np.pi, n)
    q = _axis_angle(axes, angles)
    r = quat_to_rotmat(q)
    cand = np.stack((np.trace(r, axis1=1, axis2=2), r[:, 0, 0], r[:, 1, 1], r[:, 2, 2]), -1)
    hit = np.argmax(cand, axis=-1) == branch
    assert hit.sum() > n // 3  # the branch really is exercised
    q_back = rotmat_to_quat(r[hit])
    assert np.all(q_back[:, 0] >= 0)
    np.testing.assert_allclose(np.linalg.norm(q_back, axis=1), 1.0, atol=1e-14)
    _same_rotation(q_back, q[hit], atol=1e-12)


def test_rotmat_to_quat_exact_half_turns() -> None:
    for axis in np.eye(3):
        q = _axis_angle(axis, np.pi)
        q_back = rotmat_to_quat(quat_to_rotmat(q))
        np.testing.assert_allclose(np.abs(q_back), np.abs(q), atol=1e-15)
    np.testing.assert_allclose(rotmat_to_quat(np.eye(3)), [1, 0, 0, 0], atol=1e-15)


def test_quat_exp_log_round_trip(rng: np.random.Generator) -> None:
    axes = _unit(rng, 500)
    angles = np.concatenate((rng.uniform(0, np.pi - 1e-6, 490), [0.0, 1e-14, 1e-10, 1e-9, 1e-7,
                                                                 1e-5, np.pi - 1e-9, 1.0, 2.0,
                                                                 3.0]))
    rv = axes * angles[:, None]
    q = quat_exp(rv)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-15)
    np.testing.assert_allclose(quat_log(q), rv, atol=1e-9)
    # exp(log(q)) == q (up to sign) for random q
    qr = _quats(rng, 500)
    _same_rotation(quat_exp(quat_log(qr)), qr, atol=1e-12)
    # log is the principal branch: |angle| <= pi
    assert np.all(np.linalg.norm(quat_log(qr), axis=1) <= np.pi + 1e-12)
    # exp(v) has half-angle cos: rotation by |v| about v
    np.testing.assert_allclose(quat_exp(np.array([0.0, 0.0, 1.0])),
                               [np.cos(0.5), 0, 0, np.sin(0.5)], atol=1e-15)


def test_quat_exp_small_angle_series() -> None:
    for a in (1e-9, 5e-9, 2e-8):
        rv = np.array([a, -a, 0.5 * a])
        ang = np.linalg.norm(rv)
        exact = np.concatenate(([np.cos(ang / 2)], np.sin(ang / 2) / ang * rv))
        np.testing.assert_allclose(quat_exp(rv), exact, rtol=1e-15, atol=1e-24)


def test_mrp_round_trip_near_zero(rng: np.random.Generator) -> None:
    axes = _unit(rng, 200)
    angles = 10.0 ** rng.uniform(-12, -1, 200)
    q = _axis_angle(axes, angles)
    e = quat_to_mrp(q)
    np.testing.assert_allclose(e, np.tan(angles / 4)[:, None] * axes, rtol=1e-9, atol=1e-20)
    np.testing.assert_allclose(mrp_to_quat(e), q, atol=1e-15)
    np.testing.assert_allclose(quat_to_mrp(np.array([1.0, 0, 0, 0])), [0, 0, 0])


def test_mrp_round_trip_near_180_and_shadow_set(rng: np.random.Generator) -> None:
    axes = _unit(rng, 200)
    angles = np.pi - 10.0 ** rng.uniform(-9, -1, 200)
    q = _axis_angle(axes, angles)
    e = quat_to_mrp(q)
    norms = np.linalg.norm(e, axis=1)
    assert np.all(norms <= 1.0) and np.all(norms > 0.95)  # principal set
    np.testing.assert_allclose(norms, np.tan(angles / 4), rtol=1e-12)
    _same_rotation(mrp_to_quat(e), q, atol=1e-12)
    # beyond 180 degrees (angle in (pi, 2 pi)) q has w < 0: its MRP is still principal,
    # and equals the MRP of -q
    q_over = _axis_angle(axes, 2 * np.pi - angles)
    assert np.all(q_over[:, 0] < 0)
    e_over = quat_to_mrp(q_over)
    assert np.all(np.linalg.norm(e_over, axis=1) <= 1.0)
    np.testing.assert_allclose(e_over, quat_to_mrp(-q_over), atol=1e-15)
    _same_rotation(mrp_to_quat(e_over), q_over, atol=1e-12)
    # the shadow set -e/|e|^2 is the same attitude, |shadow| >= 1, and shadow(shadow) = e
    s = mrp_shadow(e)
    assert np.all(np.linalg.norm(s, axis=1) >= 1.0)
    _same_rotation(mrp_to_quat(s), q, atol=1e-12)
    np.testing.assert_allclose(mrp_to_quat(s), -mrp_to_quat(e), atol=1e-12)
    np.testing.assert_allclose(mrp_shadow(s), e, rtol=1e-12)


def test_mrp_exactly_180_degrees() -> None:
    for axis in np.eye(3):
        e = quat_to_mrp(_axis_angle(axis, np.pi))
        np.testing.assert_allclose(np.abs(e), np.abs(axis), atol=1e-15)
        np.testing.assert_allclose(np.abs(mrp_to_quat(e)), np.concatenate(([0.0], axis)),
                                   atol=1e-15)


def test_mrp_error_and_apply_are_inverse(rng: np.random.Generator) -> None:
    q_ref, q = _quats(rng, 300), _quats(rng, 300)
    e = mrp_error(q, q_ref)
    assert np.all(np.linalg.norm(e, axis=1) <= 1.0 + 1e-12)
    _same_rotation(apply_mrp(q_ref, e), q, atol=1e-12)
    np.testing.assert_allclose(mrp_error(q_ref, q_ref), 0.0, atol=1e-15)
    # a small rotation delta about a body axis is an MRP error of delta / 4
    delta = 1e-4 * _unit(rng, 300)
    e_small = mrp_error(quat_mul(q_ref, quat_exp(delta)), q_ref)
    np.testing.assert_allclose(e_small, delta / 4, rtol=1e-6, atol=1e-14)


def test_euler_xyz_quat_matches_rotmat(rng: np.random.Generator) -> None:
    ang = rng.uniform(-np.pi, np.pi, (500, 3))
    q = euler_xyz_to_quat(ang)
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(quat_to_rotmat(q), euler_xyz_to_rotmat(ang), atol=1e-14)
    np.testing.assert_allclose(q, rotmat_to_quat(euler_xyz_to_rotmat(ang)), atol=1e-12)


def test_scalar_euler_xyz_quat_matches_the_vectorized(rng: np.random.Generator) -> None:
    ang = np.vstack([rng.uniform(-np.pi, np.pi, (500, 3)),
                     [[0.0, 0.0, 0.0], [np.pi, 0.0, 0.0], [0.0, np.pi, np.pi]]])
    q = np.array([euler_xyz_to_quat1(*map(float, a)) for a in ang])
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(q, euler_xyz_to_quat(ang), atol=1e-15)


def test_euler_xyz_is_intrinsic_x_then_y_then_z(rng: np.random.Generator) -> None:
    ang = rng.uniform(-np.pi, np.pi, (100, 3))
    ex, ey, ez = np.eye(3)
    qx = _axis_angle(ex, ang[:, 0])
    qy = _axis_angle(ey, ang[:, 1])
    qz = _axis_angle(ez, ang[:, 2])
    _same_rotation(euler_xyz_to_quat(ang), quat_mul(quat_mul(qx, qy), qz), atol=1e-14)
    # one angle alone is a rotation about that axis
    np.testing.assert_allclose(euler_xyz_to_rotmat(np.array([0.0, 0.5, 0.0])) @ [0, 0, 1],
                               [np.sin(0.5), 0, np.cos(0.5)], atol=1e-15)


def test_quat_to_euler_xyz_round_trip(rng: np.random.Generator) -> None:
    ang = np.column_stack((rng.uniform(-np.pi, np.pi, 500),
                           rng.uniform(-np.pi / 2 + 1e-3, np.pi / 2 - 1e-3, 500),
                           rng.uniform(-np.pi, np.pi, 500)))
    np.testing.assert_allclose(quat_to_euler_xyz(euler_xyz_to_quat(ang)), ang, atol=1e-9)
    # at gimbal lock the angles differ but the rotation is the same
    lock = np.array([[0.4, np.pi / 2, -0.3], [-1.0, -np.pi / 2, 0.7]])
    back = quat_to_euler_xyz(euler_xyz_to_quat(lock))
    assert np.all(back[:, 2] == 0.0)
    np.testing.assert_allclose(euler_xyz_to_rotmat(back), euler_xyz_to_rotmat(lock), atol=1e-12)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_quat_to_euler_xyz_near_gimbal_lock(rng: np.random.Generator, sign: float) -> None:
    """A flip about body y passes b = +-90 degrees: the rotation must survive the round trip."""
    for d in (0.0, 1e-15, 1e-12, 1e-10, 1e-9, 5e-9, 1e-8, 2e-8, 1e-7, 1e-6, 1e-4):
        ang = np.column_stack((rng.uniform(-np.pi, np.pi, 300),
                               np.full(300, sign * (np.pi / 2 - d)),
                               rng.uniform(-np.pi, np.pi, 300)))
        back = quat_to_euler_xyz(euler_xyz_to_quat(ang))
        np.testing.assert_allclose(euler_xyz_to_rotmat(back), euler_xyz_to_rotmat(ang),
                                   atol=1e-7, err_msg=f"{d=}")


def test_body_deviation_angle(rng: np.random.Generator) -> None:
    n = 300
    tilt = rng.uniform(0, np.pi, n)
    phi = rng.uniform(-np.pi, np.pi, n)
    horizontal = np.column_stack((np.cos(phi), np.sin(phi), np.zeros(n)))
    q_tilt = _axis_angle(horizontal, tilt)
    yaw = _axis_angle(np.array([0.0, 0, 1]), rng.uniform(-np.pi, np.pi, n))
    np.testing.assert_allclose(body_deviation_angle(q_tilt), tilt, atol=1e-7)
    # yaw-free: yaw before (about world z) or after (about body z) leaves it unchanged
    np.testing.assert_allclose(body_deviation_angle(quat_mul(yaw, q_tilt)), tilt, atol=1e-7)
    np.testing.assert_allclose(body_deviation_angle(quat_mul(q_tilt, yaw)), tilt, atol=1e-7)
    np.testing.assert_allclose(body_deviation_angle(yaw), 0.0, atol=1e-7)
    # body_z is the third column of R; tilt_angles are the arccos of its components
    q = _quats(rng, n)
    np.testing.assert_allclose(body_z(q), quat_to_rotmat(q)[:, :, 2], atol=1e-15)
    np.testing.assert_allclose(tilt_angles(q), np.arccos(quat_to_rotmat(q)[:, :, 2]), atol=1e-7)
    np.testing.assert_allclose(tilt_angles(q)[:, 2], body_deviation_angle(q), atol=1e-15)


def test_skew_is_cross_product(rng: np.random.Generator) -> None:
    a, b = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    np.testing.assert_allclose(np.einsum("nij,nj->ni", skew(a), b), np.cross(a, b), atol=1e-14)


def test_canonical_and_batched_shapes(rng: np.random.Generator) -> None:
    q = _quats(rng, 24).reshape(2, 3, 4, 4)
    c = quat_canonical(q)
    assert np.all(c[..., 0] >= 0)
    np.testing.assert_allclose(np.abs(c), np.abs(q))
    assert quat_to_rotmat(q).shape == (2, 3, 4, 3, 3)
    assert rotmat_to_quat(quat_to_rotmat(q)).shape == (2, 3, 4, 4)
    assert quat_to_mrp(q).shape == (2, 3, 4, 3)
    assert quat_log(q).shape == (2, 3, 4, 3)
    assert body_deviation_angle(q).shape == (2, 3, 4)
