"""Behaviour cloning: normalisation, training, early stopping, and the server's conventions."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from flight_server.control import PolicyRuntime, torque_to_body
from protocol import decode_policy, save_policy
from robot_model import quat_exp, quat_mul
from rtmpc.artifact import build_artifact
from rtmpc.imitation import (
    IN_STD_FLOOR,
    BcConfig,
    Normalization,
    Weights,
    body_x_axes,
    fit,
    make_mlp,
    nn_inputs,
)


def _data(n: int = 3000, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, 14)) * np.r_[[0.05] * 6, [0.3] * 4, [1.0] * 3, [1.0]]
    X[:, 1] = 0.0  # constant input (y of an xz-plane trajectory)
    A = rng.normal(size=(3, 14)) * np.array([[1e-2], [1e-6], [1e-6]])
    Y = np.tanh(X) @ A.T + np.array([7.8e-3, 0.0, 0.0])
    return X, Y, np.arange(n) // 10


def test_normalisation_floors_constant_inputs() -> None:
    X, Y, _ = _data()
    n = Normalization.fit(X, Y)
    assert n.in_std[1] == IN_STD_FLOOR[1]
    np.testing.assert_allclose(n.in_std[0], X[:, 0].std())
    np.testing.assert_allclose(n.out_mean, Y.mean(axis=0))


def test_fit_learns_and_is_deterministic() -> None:
    X, Y, step = _data()
    cfg = BcConfig(hidden=32, epochs=60, patience=60, batch=256, lr=3e-3, seed=5, threads=1)
    a = fit(X, Y, step, cfg, progress=False)
    b = fit(X, Y, step, cfg, progress=False)
    for wa, wb in zip(a.weights.layers, b.weights.layers, strict=True):
        np.testing.assert_array_equal(wa, wb)
    # well below the variance of the (normalised) targets, on held-out steps too
    assert a.val_loss < 0.05
    rel = np.abs(a.weights(X) - Y).mean(axis=0) / Y.std(axis=0)
    assert np.all(rel < 0.2)
    shapes = [w.shape for w in a.weights.layers]
    assert shapes == [(32, 14), (32,), (32, 32), (32,), (3, 32), (3,)]


def test_early_stopping_on_a_flat_validation_loss() -> None:
    X, Y, step = _data(500)
    cfg = BcConfig(hidden=8, epochs=200, patience=7, lr=1e-12, lr_final=1e-12, seed=0,
                   threads=1)
    r = fit(X, Y, step, cfg, progress=False)
    assert r.epochs < 200
    assert r.epochs - r.best_epoch == 7


def test_fine_tuning_keeps_the_normalisation_and_starts_from_the_weights() -> None:
    X, Y, step = _data(800)
    cfg = BcConfig(hidden=16, epochs=20, patience=20, seed=1, threads=1)
    a = fit(X, Y, step, cfg, progress=False)
    b = fit(X[:200] * 1.5, Y[:200], step[:200], replace(cfg, epochs=1, lr=1e-12, lr_final=1e-12),
            init=a.weights, progress=False)
    assert b.weights.norm is a.weights.norm
    for wa, wb in zip(a.weights.layers, b.weights.layers, strict=True):
        np.testing.assert_allclose(wa, wb, atol=1e-6)


def test_numpy_forward_matches_torch() -> None:
    import torch

    model = make_mlp(16, "relu", 3)
    lin = [m for m in model if isinstance(m, torch.nn.Linear)]
    layers = []
    for m in lin:
        layers += [m.weight.detach().numpy().astype(float), m.bias.detach().numpy().astype(float)]
    norm = Normalization(np.zeros(14), np.ones(14), np.zeros(3), np.ones(3))
    w = Weights(tuple(layers), norm, "relu")
    x = np.random.default_rng(0).normal(size=(50, 14))
    with torch.no_grad():
        ref = model(torch.from_numpy(x.astype(np.float32))).numpy()
    np.testing.assert_allclose(w(x), ref, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize(("canonical", "phase"), [(False, False), (True, False), (True, True)])
def test_training_conventions_match_the_flight_server_runtime(tmp_path: object,
                                                              canonical: bool,
                                                              phase: bool) -> None:
    """What rtmpc trains on (nn_inputs, torques in the NN frame) is what PolicyRuntime feeds
    the network and how it reads the output, yaw and quaternion sign included; with the
    canonical hemispheres (rtmpc.imitation.hemisphere) as the artifact's nominal too, and with
    a phase map (rtmpc.imitation.periodic.phased on the training rows, the artifact's PhaseMap
    in flight)."""
    from pathlib import Path

    from protocol import PhaseMap
    from rtmpc.imitation import canonical_nominal, phased

    rng = np.random.default_rng(9)
    T = 40
    dt = 0.005
    # up to a large pitch, as in a flip; the canonical case a whole flip (the sign jumps)
    pitch = np.linspace(0.0, 2 * np.pi if canonical else 2.5, T)
    x_mpc = np.zeros((T, 13))
    x_mpc[:, 0] = np.linspace(0, 0.2, T)
    x_mpc[:, 2] = 0.1
    x_mpc[:, 6] = np.cos(pitch / 2)
    x_mpc[:, 8] = np.sin(pitch / 2)
    u_mpc = np.tile([7.8e-3, 0.0, 0.0], (T, 1))
    model = make_mlp(8, "tanh", 1)
    import torch

    layers = []
    for m in [m for m in model if isinstance(m, torch.nn.Linear)]:
        layers += [m.weight.detach().numpy().astype(float), m.bias.detach().numpy().astype(float)]
    norm = Normalization(rng.normal(size=14) * 0.01, np.full(14, 0.7), np.array([7.8e-3, 0, 0]),
                         np.array([1e-3, 1e-6, 1e-6]))
    w = Weights(tuple(layers), norm, "tanh")
    x_nom = canonical_nominal(x_mpc) if canonical else x_mpc
    if canonical:
        assert np.any(np.sum(x_nom[1:, 6:10] * x_nom[:-1, 6:10], axis=1) < 0)  # a jump
    ph = PhaseMap(start=0.02, period=0.05, repeats=3) if phase else None
    art = build_artifact("t", w, dt, x_nom, u_mpc, np.ones(12), {}, phase=ph)
    p = Path(str(tmp_path)) / "t.npz"
    save_policy(p, art)
    rt = PolicyRuntime(decode_policy(p.read_bytes()))
    r1 = body_x_axes(x_nom[:, 6:10])
    for k in rng.integers(0, T, 25):
        yaw = rng.uniform(-np.pi, np.pi)
        q = quat_mul(quat_exp(np.array([0.0, 0.0, yaw])),
                     quat_mul(x_mpc[k, 6:10], quat_exp(rng.normal(size=3) * 0.05)))
        q = q * (1 if rng.uniform() < 0.5 else -1)  # either sign
        x = np.r_[x_mpc[k, 0:6] + rng.normal(size=6) * 0.01, q, rng.normal(size=3)]
        got = rt(x[0:3], x[3:6], x[6:10], x[10:13], k * dt)
        X, rm = nn_inputs(x[None], np.array([k * dt]), r1[k:k + 1], x_nom[k:k + 1, 6:10])
        y = w(phased(X, ph))[0]
        tau = torque_to_body(y[1:3], rm[0])
        np.testing.assert_allclose(got, [y[0], tau[0], tau[1]], rtol=1e-9, atol=1e-15)
        assert abs(tau[2]) < 1e-15
