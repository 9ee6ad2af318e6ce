"""A steady external force shown to a policy as a tilted gravity.

The module under test is flight_server.control.compensation.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from flight_server.control import ForceCompensation
from robot_model import quat_exp, quat_mul, quat_normalize, quat_to_rotmat

M, G = 7.5e-4, 9.81
MG = M * G


def _comp(max_tilt_deg: float = 35.0) -> ForceCompensation:
    return ForceCompensation(M, G, math.radians(max_tilt_deg))


def test_no_force_is_no_change(rng: np.random.Generator) -> None:
    c = _comp()
    c.update(np.zeros(3))
    q = quat_normalize(rng.normal(size=4))
    np.testing.assert_allclose(c.perceive(q), q, atol=1e-15)
    assert c.scale == 1.0 and c.tilt == 0.0


def test_the_trim_attitude_is_seen_upright() -> None:
    """Under a horizontal push F the robot hovers tilted against it: that attitude is
    perceived upright and the thrust scale is |(F, m g)| / (m g)."""
    c = _comp()
    f = np.array([2.26e-3, 2.26e-3, 0.0])       # 1.6 m/s wind at 45 deg, c_d 0.002 N s/m
    c.update(f)
    n = np.array([-f[0], -f[1], MG]) / np.linalg.norm([-f[0], -f[1], MG])
    axis = np.cross([0.0, 0.0, 1.0], n)
    ang = math.asin(float(np.linalg.norm(axis)))
    q_trim = quat_exp(axis / np.linalg.norm(axis) * ang)
    np.testing.assert_allclose(quat_to_rotmat(q_trim)[:, 2], n, atol=1e-12)
    qp = c.perceive(q_trim)
    np.testing.assert_allclose(quat_to_rotmat(qp)[:, 2], [0.0, 0.0, 1.0], atol=1e-12)
    assert c.scale == pytest.approx(math.hypot(math.hypot(f[0], f[1]), MG) / MG, rel=1e-12)
    assert math.degrees(c.tilt) == pytest.approx(23.0, abs=0.5)


def test_the_policy_sees_its_own_plant_turned_and_scaled(rng: np.random.Generator) -> None:
    """For any attitude q, policy thrust F_nn and horizontal force F: the true acceleration
    R(q) e3 s F_nn / m - g e3 + F / m equals s R_w (R(q') e3 F_nn / m - g e3), q' the
    perceived attitude."""
    c = _comp()
    for _ in range(20):
        f = rng.normal(size=3) * 1.5e-3
        c.update(f)
        f[2] = 0.0   # the vertical part is left to the policy
        q = quat_normalize(rng.normal(size=4))
        f_nn = rng.uniform(0.3, 2.0) * MG
        qp = c.perceive(q).copy()
        a_true = quat_to_rotmat(q)[:, 2] * c.scale * f_nn / M - np.array([0, 0, G]) + f / M
        # R_w from q = q_w ⊗ q'
        q_w = quat_mul(q, np.array([qp[0], -qp[1], -qp[2], -qp[3]]))
        r_w = quat_to_rotmat(q_w)
        a_seen = quat_to_rotmat(qp)[:, 2] * f_nn / M - np.array([0, 0, G])
        np.testing.assert_allclose(a_true, c.scale * r_w @ a_seen, atol=1e-9)
        # a rotation of the world about a horizontal axis: body yaw rates are not involved
        assert abs(q_w[3]) < 1e-12


def test_the_tilt_is_capped() -> None:
    c = _comp(max_tilt_deg=20.0)
    f = np.array([0.0, 6.0e-3, 0.0])            # would need 39 deg
    c.update(f)
    assert math.degrees(c.tilt) == pytest.approx(20.0, rel=1e-9)
    q = c.perceive(np.array([1.0, 0.0, 0.0, 0.0]))
    assert math.degrees(2.0 * math.acos(min(1.0, abs(float(q[0]))))) == pytest.approx(20.0)


def test_the_vertical_part_is_ignored() -> None:
    c = _comp()
    c.update(np.array([1.0e-3, -0.5e-3, 0.0]))
    q0, s0 = c.perceive(np.array([1.0, 0.0, 0.0, 0.0])).copy(), c.scale
    for fz in (-3.0e-3, 2.0 * MG):
        c.update(np.array([1.0e-3, -0.5e-3, fz]))
        np.testing.assert_array_equal(c.perceive(np.array([1.0, 0.0, 0.0, 0.0])), q0)
        assert c.scale == s0


def test_the_thrust_is_scaled_and_offset_by_the_vertical_force_only_when_asked() -> None:
    up = np.array([1.0, 0.0, 0.0, 0.0])
    flipped = np.array([0.0, 1.0, 0.0, 0.0])          # upside down about body x
    tilted = quat_exp(np.array([0.0, math.radians(60.0), 0.0]))
    f = np.array([0.8e-3, 0.0, 0.4e-3])               # a push up: a rig lighter than the model
    plain = _comp()
    plain.update(f)
    assert plain.thrust(MG, up) == plain.scale * MG == plain.thrust(MG, flipped)
    v = ForceCompensation(M, G, math.radians(35.0), vertical=True)
    v.update(f)
    assert v.scale == plain.scale
    assert v.thrust(MG, up) == pytest.approx(v.scale * MG - 0.4e-3, rel=1e-12)
    # upside down the offset turns with the thrust; at 60 deg of tilt half of it acts
    assert v.thrust(MG, flipped) == pytest.approx(v.scale * MG + 0.4e-3, rel=1e-12)
    assert v.thrust(MG, tilted) == pytest.approx(v.scale * MG - 0.2e-3, rel=1e-9)


def test_bad_tilt_bound() -> None:
    with pytest.raises(ValueError, match="max_tilt"):
        ForceCompensation(M, G, math.radians(95.0))
