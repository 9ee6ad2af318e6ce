"""Frame alignment R_match (Supplement): construction, yaw invariance, torque round trip."""

from __future__ import annotations

import numpy as np
import pytest

from flight_server.control import Aligner, align, same_hemisphere, torque_to_body, yaw_cs
from robot_model import quat_exp, quat_mul, quat_normalize, quat_to_rotmat


def _rz_quat(a: float) -> np.ndarray:
    return np.array([np.cos(a / 2), 0.0, 0.0, np.sin(a / 2)])


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _paper_r_nn(q: np.ndarray, r1: np.ndarray) -> np.ndarray:
    """The Supplement's construction, column by column."""
    r = quat_to_rotmat(q)
    z = r[:, 2]
    y = np.cross(z, r1)
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    x /= np.linalg.norm(x)
    return np.column_stack((x, y, z))


def _random_cases(rng: np.random.Generator, n: int):
    q = quat_normalize(rng.normal(size=(n, 4)))
    r1 = rng.normal(size=(n, 3))
    r1 /= np.linalg.norm(r1, axis=1, keepdims=True)
    w = rng.normal(scale=5.0, size=(n, 3))
    return q, w, r1


def test_matches_the_supplement_construction() -> None:
    rng = np.random.default_rng(1)
    q, w, r1 = _random_cases(rng, 200)
    q_nn, w_nn, rm = align(q, w, r1)
    for i in range(len(q)):
        r_nn = _paper_r_nn(q[i], r1[i])
        np.testing.assert_allclose(quat_to_rotmat(q_nn[i]), r_nn, atol=1e-12)
        r = quat_to_rotmat(q[i])
        np.testing.assert_allclose(rm[i], r_nn.T @ r, atol=1e-12)
        np.testing.assert_allclose(w_nn[i], r_nn.T @ r @ w[i], atol=1e-11)
        # R_match only turns about body z
        assert rm[i][2, 2] == pytest.approx(1.0, abs=1e-12)


def test_identity_when_yaw_already_matches() -> None:
    rng = np.random.default_rng(2)
    q, w, _ = _random_cases(rng, 50)
    r1_own = quat_to_rotmat(q)[:, :, 0]  # the body's own x-axis
    q_nn, w_nn, rm = align(q, w, r1_own)
    np.testing.assert_allclose(q_nn, q, atol=1e-12)
    np.testing.assert_allclose(w_nn, w, atol=1e-12)
    np.testing.assert_allclose(rm, np.broadcast_to(np.eye(3), rm.shape), atol=1e-12)


def test_upright_is_a_pure_yaw_correction() -> None:
    for psi, psi_ref in [(0.3, 0.0), (-2.5, 1.0), (3.0, -3.0)]:
        q = _rz_quat(psi)
        r1 = _rz(psi_ref)[:, 0]
        q_nn, _, rm = align(q, np.zeros(3), r1)
        np.testing.assert_allclose(quat_to_rotmat(q_nn), _rz(psi_ref), atol=1e-12)
        np.testing.assert_allclose(rm, _rz(psi - psi_ref), atol=1e-12)


def test_yaw_invariance_of_the_nn_inputs() -> None:
    """Turning the body about its own z (same physical rotation rate) changes nothing the
    NN sees."""
    rng = np.random.default_rng(3)
    q, w, r1 = _random_cases(rng, 100)
    q_nn, w_nn, _ = align(q, w, r1)
    for alpha in (0.7, -2.0, np.pi):
        q2 = quat_mul(q, _rz_quat(alpha))
        w2 = w @ _rz(alpha)  # Rz(alpha)^T w, row-wise
        q_nn2, w_nn2, _ = align(q2, w2, r1)
        np.testing.assert_allclose(same_hemisphere(q_nn2, q_nn), q_nn, atol=1e-12)
        np.testing.assert_allclose(w_nn2, w_nn, atol=1e-10)


def test_torque_round_trip() -> None:
    rng = np.random.default_rng(4)
    q, w, r1 = _random_cases(rng, 100)
    q_nn, _, rm = align(q, w, r1)
    tau_nn = rng.normal(scale=1e-5, size=(100, 2))
    tau = torque_to_body(tau_nn, rm)
    np.testing.assert_allclose(tau[:, 2], 0.0, atol=1e-20)  # still producible: no yaw torque
    back = np.einsum("nij,nj->ni", rm, tau)
    np.testing.assert_allclose(back[:, :2], tau_nn, atol=1e-18)
    # the same torque in the world frame
    world_nn = np.einsum("nij,nj->ni", quat_to_rotmat(q_nn), np.c_[tau_nn, np.zeros(100)])
    world_b = np.einsum("nij,nj->ni", quat_to_rotmat(q), tau)
    np.testing.assert_allclose(world_b, world_nn, atol=1e-18)


def test_scalar_aligner_equals_batched() -> None:
    rng = np.random.default_rng(5)
    q, w, r1 = _random_cases(rng, 100)
    q_nn, w_nn, rm = align(q, w, r1)
    al = Aligner()
    for i in range(100):
        al.update(q[i], w[i], r1[i])
        np.testing.assert_allclose(al.q_nn, q_nn[i], atol=1e-13)
        np.testing.assert_allclose(al.omega_nn, w_nn[i], atol=1e-12)
        tx, ty = al.torque_to_body(1e-5, -2e-5)
        np.testing.assert_allclose([tx, ty], torque_to_body(np.array([1e-5, -2e-5]), rm[i])[:2],
                                   atol=1e-18)
        c, s = yaw_cs(q[i], r1[i])
        assert (c, s) == (al.c, al.s)


def test_hemisphere_follows_the_reference() -> None:
    q = quat_exp(np.array([0.0, 3.0, 0.0]))
    r1 = quat_to_rotmat(q)[:, 0]
    al = Aligner()
    al.update(q, np.zeros(3), r1, q_ref=-q)
    np.testing.assert_allclose(al.q_nn, -q, atol=1e-12)
    al.update(q, np.zeros(3), r1, q_ref=q)
    np.testing.assert_allclose(al.q_nn, q, atol=1e-12)
    np.testing.assert_allclose(same_hemisphere(-q, q), q)


def test_degenerate_body_z_along_reference_x_is_identity() -> None:
    q = quat_exp(np.array([0.0, np.pi / 2, 0.0]))  # body z along world x
    q_nn, w_nn, rm = align(q, np.array([1.0, 2.0, 3.0]), np.array([1.0, 0.0, 0.0]))
    np.testing.assert_allclose(rm, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(q_nn, q, atol=1e-12)
    np.testing.assert_allclose(w_nn, [1.0, 2.0, 3.0], atol=1e-12)
