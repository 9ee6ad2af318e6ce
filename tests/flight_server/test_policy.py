"""Policy runtime against a straightforward reference implementation; no torch."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from flight_server.control import PolicyRuntime
from protocol import PhaseMap, PolicyArtifact, load_policy, save_policy
from robot_model import quat_exp, quat_mul, quat_normalize, quat_to_rotmat, rotmat_to_quat


def make_artifact(rng: np.random.Generator, n: int, activation: str = "tanh",
                  T: int = 101, dt: float = 0.01) -> PolicyArtifact:
    t = np.arange(T) * dt
    yaw = 0.8 * np.sin(t)
    pitch = 2.0 * t  # a slow flip about y, so the quaternion changes hemisphere
    q = quat_mul(np.stack((np.cos(yaw / 2), 0 * t, 0 * t, np.sin(yaw / 2)), -1),
                 np.stack((np.cos(pitch / 2), 0 * t, np.sin(pitch / 2), 0 * t), -1))
    x_mpc = np.zeros((T, 13))
    x_mpc[:, 6:10] = q
    r1 = quat_to_rotmat(q)[:, :, 0]
    return PolicyArtifact(
        name="test", hidden=n, activation=activation,
        weights=(rng.normal(size=(n, 14)) / 4, rng.normal(size=n) / 4,
                 rng.normal(size=(n, n)) / np.sqrt(n), rng.normal(size=n) / 4,
                 rng.normal(size=(3, n)) / np.sqrt(n), rng.normal(size=3) / 4),
        in_mean=rng.normal(size=14) * 0.1, in_std=rng.uniform(0.5, 2.0, 14),
        out_mean=np.array([7.8e-3, 0.0, 0.0]), out_std=np.array([2e-3, 3e-5, 3e-5]),
        dt=dt, t=t, x_mpc=x_mpc, u_mpc=np.zeros((T, 3)), xp_mpc=np.zeros((T, 12)),
        dxp=np.ones(12), r1_mpc=r1,
    )


def reference_policy(art: PolicyArtifact, p, v, q, omega, t) -> np.ndarray:
    """The paper's formulas written out plainly (the network's time input through the
    artifact's phase map, when it has one)."""
    t = min(max(t, 0.0), float(art.t[-1]))
    t_nn = t
    if art.phase is not None:
        ph = art.phase
        m = int(np.clip(np.floor((t - ph.start) / ph.period), 0, ph.repeats - 1))
        t_nn = t - m * ph.period
    # r1_mpc(t) by linear interpolation; the expert quaternion at the nearest sample
    r1 = np.array([np.interp(t, art.t, art.r1_mpc[:, k]) for k in range(3)])
    q_mpc = art.x_mpc[int(np.argmin(np.abs(art.t - t))), 6:10]
    r = quat_to_rotmat(q)
    z = r[:, 2]
    y = np.cross(z, r1)
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    x /= np.linalg.norm(x)
    r_nn = np.column_stack((x, y, z))
    r_match = r_nn.T @ r
    q_nn = rotmat_to_quat(r_nn)
    if q_nn @ q_mpc < 0:
        q_nn = -q_nn
    w_nn = r_match @ omega
    xin = np.concatenate((p, v, q_nn, w_nn, [t_nn]))
    w1, b1, w2, b2, w3, b3 = art.weights
    act = np.tanh if art.activation == "tanh" else (lambda a: np.maximum(a, 0.0))
    xn = (xin - art.in_mean) / art.in_std
    h = act(w1 @ xn + b1)
    h = act(w2 @ h + b2)
    y_out = art.out_mean + art.out_std * (w3 @ h + b3)
    tau = r_match.T @ np.array([y_out[1], y_out[2], 0.0])
    assert abs(tau[2]) < 1e-15
    return np.array([y_out[0], tau[0], tau[1]])


def _states(rng: np.random.Generator, k: int):
    for _ in range(k):
        yield (rng.normal(scale=0.2, size=3), rng.normal(size=3),
               quat_normalize(rng.normal(size=4)), rng.normal(scale=10, size=3),
               float(rng.uniform(-0.1, 1.1)))


@pytest.mark.parametrize(("n", "act"), [(8, "tanh"), (32, "relu"), (128, "tanh")])
def test_matches_reference_implementation(n: int, act: str) -> None:
    rng = np.random.default_rng(n)
    art = make_artifact(rng, n, act)
    pol = PolicyRuntime(art)
    for p, v, q, w, t in _states(rng, 200):
        want = reference_policy(art, p, v, q, w, t)
        got = pol(p, v, q, w, t)
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-16)


def test_out_buffer_and_repeatability() -> None:
    rng = np.random.default_rng(7)
    art = make_artifact(rng, 16)
    pol = PolicyRuntime(art)
    buf = np.zeros(3)
    p, v, q, w, t = next(_states(rng, 1))
    first = pol(p, v, q, w, t).copy()
    res = pol(p, v, q, w, t, out=buf)
    assert res is buf
    np.testing.assert_array_equal(buf, first)


def test_without_alignment_is_the_plain_mlp() -> None:
    rng = np.random.default_rng(8)
    art = make_artifact(rng, 16, "relu")
    pol = PolicyRuntime(art, align=False)
    w1, b1, w2, b2, w3, b3 = art.weights
    for p, v, q, w, t in _states(rng, 20):
        tc = min(max(t, 0.0), 1.0)
        xn = (np.concatenate((p, v, q, w, [tc])) - art.in_mean) / art.in_std
        h = np.maximum(w2 @ np.maximum(w1 @ xn + b1, 0) + b2, 0)
        want = art.out_mean + art.out_std * (w3 @ h + b3)
        np.testing.assert_allclose(pol(p, v, q, w, t), want, rtol=1e-10, atol=1e-16)


def test_output_is_yaw_consistent() -> None:
    """Turning the body about its z-axis leaves F and the world-frame torque unchanged."""
    rng = np.random.default_rng(9)
    art = make_artifact(rng, 32)
    pol = PolicyRuntime(art)
    for p, v, q, w, t in _states(rng, 30):
        u = pol(p, v, q, w, t)
        a = float(rng.uniform(-np.pi, np.pi))
        rz = quat_exp(np.array([0.0, 0.0, a]))
        q2 = quat_mul(q, rz)
        w2 = quat_to_rotmat(rz).T @ w
        u2 = pol(p, v, q2, w2, t)
        assert u2[0] == pytest.approx(u[0], rel=1e-12)
        tw = quat_to_rotmat(q) @ np.array([u[1], u[2], 0.0])
        tw2 = quat_to_rotmat(q2) @ np.array([u2[1], u2[2], 0.0])
        np.testing.assert_allclose(tw2, tw, atol=1e-17)


def test_time_is_clamped_to_the_trained_range() -> None:
    rng = np.random.default_rng(10)
    art = make_artifact(rng, 8)
    pol = PolicyRuntime(art)
    p, v, q, w, _ = next(_states(rng, 1))
    np.testing.assert_array_equal(pol(p, v, q, w, 5.0), pol(p, v, q, w, art.duration))
    np.testing.assert_array_equal(pol(p, v, q, w, -1.0), pol(p, v, q, w, 0.0))


def test_phase_map_feeds_the_network_the_first_repeats_time() -> None:
    """With a PhaseMap only the network's time input changes: alignment, hemisphere and
    clamping keep trajectory time, and a state at t in the k-th repeat gives what the same
    network gives with time t - k period (the alignment fixed by align=False)."""
    rng = np.random.default_rng(12)
    art = replace(make_artifact(rng, 16), phase=PhaseMap(start=0.2, period=0.25, repeats=3))
    pol = PolicyRuntime(art)
    for p, v, q, w, t in _states(rng, 200):
        np.testing.assert_allclose(pol(p, v, q, w, t), reference_policy(art, p, v, q, w, t),
                                   rtol=1e-10, atol=1e-16)
    plain = PolicyRuntime(replace(art, phase=None), align=False)
    phased_pol = PolicyRuntime(art, align=False)
    p, v, q, w, _ = next(_states(rng, 1))
    for t, t_nn in ((0.1, 0.1), (0.3, 0.3), (0.5, 0.25), (0.64, 0.39), (0.8, 0.3), (1.0, 0.5)):
        np.testing.assert_allclose(phased_pol(p, v, q, w, t), plain(p, v, q, w, t_nn),
                                   rtol=1e-12, atol=1e-18)
    assert not np.allclose(phased_pol(p, v, q, w, 0.5), plain(p, v, q, w, 0.5))


def test_loads_a_saved_artifact(tmp_path: Path) -> None:
    rng = np.random.default_rng(11)
    art = make_artifact(rng, 16)
    save_policy(tmp_path / "p.npz", art)
    pol = PolicyRuntime(load_policy(tmp_path / "p.npz"))
    for p, v, q, w, t in _states(rng, 5):
        np.testing.assert_allclose(pol(p, v, q, w, t), reference_policy(art, p, v, q, w, t),
                                   rtol=1e-10, atol=1e-16)
