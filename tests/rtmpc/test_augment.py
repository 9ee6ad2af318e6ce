"""Sampling augmentation: tube sampling, tangential-predictor labels, projection onto U_mpc."""

from __future__ import annotations

import numpy as np

from robot_model import input_polytope, load_robot_params, quat_conj, quat_mul
from rtmpc.expert import input_scale
from rtmpc.imitation import (
    AugmentConfig,
    Dataset,
    nn_inputs,
    outputs_to_nn,
    project_polytope,
    sample_tube_states,
)
from rtmpc.imitation.augment import augment

PARAMS = load_robot_params()
FMAX = np.array([3.0e-3, 3.1e-3, 2.9e-3, 3.2e-3])
U_SET = input_polytope(PARAMS.arm_x, PARAMS.arm_y, FMAX)
SCALE = input_scale(PARAMS)


def _traj(T: int = 30) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = 0.005 * np.arange(T)
    x = np.zeros((T, 13))
    x[:, 0] = 0.3 * t
    x[:, 2] = 0.1
    pitch = np.linspace(0.0, 0.8, T)
    x[:, 6] = np.cos(pitch / 2)
    x[:, 8] = np.sin(pitch / 2)
    x[:, 11] = 2.0
    u = np.tile([PARAMS.weight, 0.0, 1e-6], (T, 1))
    return t, x, u


DX = np.array([0.01, 0.02, 0.01, 0.1, 0.1, 0.1, 0.01, 0.02, 0.03, 0.01, 1.0, 1.0, 0.3])


def test_projection_keeps_inside_points_and_lands_on_the_polytope() -> None:
    rng = np.random.default_rng(1)
    G, h = U_SET
    u = rng.normal(size=(400, 3)) * SCALE * np.array([0.5, 0.6, 0.6]) \
        + np.array([PARAMS.weight, 0.0, 0.0])
    p = project_polytope(u, G, h, SCALE)
    inside = np.all(u @ G.T <= h, axis=1)
    assert 20 < inside.sum() < 380  # both kinds present
    np.testing.assert_array_equal(p[inside], u[inside])
    assert np.all(p @ G.T <= h + 1e-9 * np.abs(h).max())
    # idempotent, and no feasible point is nearer (in the scaled coordinates)
    np.testing.assert_allclose(project_polytope(p, G, h, SCALE), p, atol=1e-15)
    cand = rng.normal(size=(20000, 3)) * SCALE * 0.4 + np.array([PARAMS.weight, 0, 0])
    cand = cand[np.all(cand @ G.T <= h, axis=1)]
    for i in np.nonzero(~inside)[0][:30]:
        d_p = np.sum(((p[i] - u[i]) / SCALE) ** 2)
        d_c = np.min(np.sum(((cand - u[i]) / SCALE) ** 2, axis=1))
        assert d_p <= d_c + 1e-12


def test_samples_lie_inside_the_tube() -> None:
    _, x, _ = _traj()
    xs = sample_tube_states(x, DX, 150, np.random.default_rng(2))
    assert xs.shape == (30, 150, 13)
    d = np.abs(xs - x[:, None, :])
    for sl in (slice(0, 3), slice(3, 6), slice(10, 13)):
        assert np.all(d[..., sl] <= DX[sl] + 1e-15)
        # the box is used, not a sliver of it
        assert np.all(d[..., sl].max(axis=(0, 1)) > 0.9 * DX[sl])
    np.testing.assert_allclose(np.linalg.norm(xs[..., 6:10], axis=-1), 1.0, atol=1e-12)
    assert np.all(d[..., 6:10] <= DX[6:10] + 1e-12)
    # the attitude is tilted about body x and y, explored, and never turned about body z
    rel = quat_mul(quat_conj(np.repeat(x[:, None, 6:10], 150, axis=1)), xs[..., 6:10])
    assert np.all(np.abs(rel[..., 1:3]).max(axis=(0, 1)) > 0.3 * DX[7:9])
    np.testing.assert_allclose(rel[..., 3], 0.0, atol=1e-12)
    turned = sample_tube_states(x, DX, 150, np.random.default_rng(2), yaw=True)
    rel = quat_mul(quat_conj(np.repeat(x[:, None, 6:10], 150, axis=1)), turned[..., 6:10])
    assert np.abs(rel[..., 3]).max() > 0.3 * DX[9]


def test_tilt_only_labels_are_locally_a_function_of_the_network_inputs() -> None:
    from rtmpc.evaluation import unexplained

    t, x, u = _traj()
    x[:, 9] = np.sin(0.3)  # a yawed, pitched reference: the alignment acts
    x[:, 6:10] /= np.linalg.norm(x[:, 6:10], axis=1, keepdims=True)
    rng = np.random.default_rng(5)
    K = rng.normal(size=(30, 3, 13)) * np.array([1e-3, 1e-5, 1e-5])[:, None]
    wide = DX.copy()
    wide[9] = 0.3  # the tube is wide in yaw, as the library's are
    rem = {}
    for yaw in (False, True):
        d = augment(t, x, u, K, wide, U_SET, SCALE, AugmentConfig(60, 1, yaw=yaw),
                    include_demo=False)
        rem[yaw] = unexplained(d.X, d.Y, d.step)[1]
    # tilt only: what is left is second order in the tilt (the quaternion's and the
    # alignment's curvature), ~1e-4 of the variance; with yaw drawn, two orders more
    assert np.all(rem[False] < 1e-3)
    assert np.all(rem[True] > 30 * rem[False])


def test_samples_stay_above_the_floor() -> None:
    _, x, _ = _traj()
    x[:, 2] = 0.0
    xs = sample_tube_states(x, DX, 50, np.random.default_rng(3))
    assert xs[..., 2].min() == 0.0 and xs[..., 2].max() > 0.005


def test_labels_are_the_tangential_predictor_in_the_nn_frame() -> None:
    t, x, u = _traj()
    rng = np.random.default_rng(4)
    K = rng.normal(size=(30, 3, 13)) * np.array([1e-3, 1e-7, 1e-7])[:, None]
    K[5] = np.nan
    cfg = AugmentConfig(samples_per_step=40, seed=7)
    d = augment(t, x, u, K, DX, U_SET, SCALE, cfg, meta={"config_hash": "abc"})
    assert d.size == 30 + 29 * 40
    assert d.meta["augment"]["seed"] == 7 and d.meta["config_hash"] == "abc"
    assert not np.any(d.step[30:] == 5)  # no samples where K is missing
    # rebuild the labels of the samples: same draw, body-frame predictor, then NN frame
    xs = sample_tube_states(x, DX, 40, np.random.default_rng(7))
    good = np.arange(30) != 5
    ua = u[:, None, :] + np.einsum("tij,tnj->tni", np.nan_to_num(K), xs - x[:, None, :])
    ua = project_polytope(ua[good].reshape(-1, 3), *U_SET, SCALE)
    xg = xs[good].reshape(-1, 13)
    steps = np.repeat(np.nonzero(good)[0], 40)
    r1 = np.stack([1 - 2 * (x[:, 8] ** 2 + x[:, 9] ** 2), 2 * (x[:, 7] * x[:, 8] + x[:, 6]
                   * x[:, 9]), 2 * (x[:, 7] * x[:, 9] - x[:, 6] * x[:, 8])], axis=1)
    X, rm = nn_inputs(xg, t[steps], r1[steps], x[steps, 6:10])
    np.testing.assert_allclose(d.X[30:], X, atol=1e-12)
    np.testing.assert_allclose(d.Y[30:], outputs_to_nn(ua, rm), atol=1e-15)
    # the demonstration pairs come first, unchanged (upright-ish reference: F kept)
    np.testing.assert_allclose(d.Y[:30, 0], u[:, 0])


def test_augmentation_is_seeded_and_round_trips(tmp_path: object) -> None:
    t, x, u = _traj(10)
    K = np.zeros((10, 3, 13))
    a = augment(t, x, u, K, DX, U_SET, SCALE, AugmentConfig(20, seed=3))
    b = augment(t, x, u, K, DX, U_SET, SCALE, AugmentConfig(20, seed=3))
    c = augment(t, x, u, K, DX, U_SET, SCALE, AugmentConfig(20, seed=4))
    np.testing.assert_array_equal(a.X, b.X)
    assert not np.allclose(a.X, c.X)
    # K = 0: every label is the expert's own input (inside U_mpc), torques rotated only
    np.testing.assert_allclose(a.Y[:, 0], PARAMS.weight)
    np.testing.assert_allclose(np.hypot(a.Y[:, 1], a.Y[:, 2]), 1e-6, rtol=1e-9)
    from pathlib import Path

    p = Path(str(tmp_path)) / "d.npz"
    a.save(p)
    r = Dataset.load(p)
    np.testing.assert_array_equal(r.X, a.X)
    assert r.meta == a.meta


def test_nn_inputs_put_the_quaternion_on_the_expert_hemisphere() -> None:
    t, x, _ = _traj(5)
    xm = x.copy()
    xm[:, 6:10] *= -1.0
    r1 = np.tile([1.0, 0.0, 0.0], (5, 1))
    X1, _ = nn_inputs(x, t, r1, x[:, 6:10])
    X2, _ = nn_inputs(xm, t, r1, x[:, 6:10])
    np.testing.assert_allclose(X1, X2, atol=1e-12)
    assert np.all(np.sum(X1[:, 6:10] * x[:, 6:10], axis=1) > 0)


def test_projection_rejects_nothing_inside() -> None:
    u = np.array([[PARAMS.weight, 0.0, 0.0]])
    np.testing.assert_array_equal(project_polytope(u, *U_SET, SCALE), u)


def test_wide_share_of_the_samples_is_drawn_in_a_wider_box() -> None:
    """wide_scale 2, share 0.25 of 40: per step 30 samples in the tube, then 10 in a box twice
    as wide (beyond the tube, inside twice it), labelled by the same predictor; wide_scale 1
    draws exactly what the default does."""
    t, x, u = _traj()
    rng = np.random.default_rng(4)
    K = rng.normal(size=(30, 3, 13)) * np.array([1e-3, 1e-7, 1e-7])[:, None]
    base = augment(t, x, u, K, DX, U_SET, SCALE, AugmentConfig(40, seed=7))
    same = augment(t, x, u, K, DX, U_SET, SCALE, AugmentConfig(40, seed=7, wide_scale=1.0,
                                                                  wide_share=0.25))
    np.testing.assert_array_equal(base.X, same.X)
    cfg = AugmentConfig(40, seed=7, wide_scale=2.0, wide_share=0.25)
    assert cfg.wide_samples == 10
    wide = augment(t, x, u, K, DX, U_SET, SCALE, cfg)
    assert wide.size == base.size
    # rebuild the draw: 30 in the tube, then 10 in twice the tube, from one generator
    g = np.random.default_rng(7)
    xs = np.concatenate((sample_tube_states(x, DX, 30, g),
                         sample_tube_states(x, 2.0 * DX, 10, g)), axis=1)
    d = np.abs(xs - x[:, None, :])
    for sl in (slice(0, 3), slice(3, 6), slice(10, 13)):
        assert np.all(d[:, :30, sl] <= DX[sl] + 1e-15)
        assert np.all(d[:, 30:, sl] <= 2.0 * DX[sl] + 1e-15)
        assert np.any(d[:, 30:, sl] > 1.5 * DX[sl])
    ua = u[:, None, :] + np.einsum("tij,tnj->tni", K, xs - x[:, None, :])
    ua = project_polytope(ua.reshape(-1, 3), *U_SET, SCALE)
    steps = np.repeat(np.arange(30), 40)
    r1 = np.stack([1 - 2 * (x[:, 8] ** 2 + x[:, 9] ** 2), 2 * (x[:, 7] * x[:, 8] + x[:, 6]
                   * x[:, 9]), 2 * (x[:, 7] * x[:, 9] - x[:, 6] * x[:, 8])], axis=1)
    X, rm = nn_inputs(xs.reshape(-1, 13), t[steps], r1[steps], x[steps, 6:10])
    np.testing.assert_allclose(wide.X[30:], X, atol=1e-12)
    np.testing.assert_allclose(wide.Y[30:], outputs_to_nn(ua, rm), atol=1e-15)
    assert wide.meta["augment"]["wide_scale"] == 2.0


def test_wide_sampling_options_are_checked() -> None:
    import pytest

    for bad in ({"wide_scale": 0.5}, {"wide_share": 1.5}, {"wide_share": -0.1}):
        with pytest.raises(ValueError, match="wide_scale"):
            AugmentConfig(**bad)  # type: ignore[arg-type]


def test_the_ancillary_controller_is_the_label_law() -> None:
    """rtmpc.evaluation.ancillary at a sampled state gives the label augment gives it, in the
    body frame (before the NN-frame rotation): clip(u_mpc + K dx); -q the same; no K, u_mpc."""
    from rtmpc.evaluation import AncillaryController

    t, x, u = _traj()
    rng = np.random.default_rng(5)
    K = rng.normal(size=(30, 3, 13)) * np.array([1e-3, 1e-7, 1e-7])[:, None]
    K[7] = np.nan
    ctl = AncillaryController(t, x, u, K, U_SET, SCALE)
    xs = sample_tube_states(x, DX, 3, np.random.default_rng(6))
    for k in (0, 7, 12, 29):
        for j in range(3):
            s = xs[k, j]
            want = u[k] if k == 7 else project_polytope(
                (u[k] + K[k] @ (s - x[k]))[None], *U_SET, SCALE)[0]
            got = ctl(s[0:3], s[3:6], s[6:10], s[10:13], float(t[k]) + 0.001)
            np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-15)
            np.testing.assert_allclose(ctl(s[0:3], s[3:6], -s[6:10], s[10:13], float(t[k])),
                                       want, rtol=1e-12, atol=1e-15)
    # clamped at the ends of the demonstration
    s = xs[29, 0]
    np.testing.assert_array_equal(ctl(s[0:3], s[3:6], s[6:10], s[10:13], 99.0),
                                  ctl(s[0:3], s[3:6], s[6:10], s[10:13], float(t[29])))


def test_yaw_free_states_are_what_the_network_sees_without_the_yaw() -> None:
    from flight_server.control import yaw_correction
    from robot_model import quat_exp, quat_to_rotmat
    from rtmpc.imitation import yaw_free

    rng = np.random.default_rng(4)
    n = 50
    q_ref = quat_exp(rng.normal(scale=0.8, size=(n, 3)))  # expert attitudes, through flips
    q_ref /= np.linalg.norm(q_ref, axis=1, keepdims=True)
    r1 = quat_to_rotmat(q_ref)[:, :, 0]
    tilt = rng.normal(scale=0.1, size=(n, 3))
    tilt[:, 2] = rng.choice([-1.0, 1.0], n) * rng.uniform(0.2, 1.0, n)  # yaw about body z
    q = quat_mul(q_ref, quat_exp(0.5 * tilt))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    x = np.concatenate((rng.normal(size=(n, 6)), q, rng.normal(scale=5.0, size=(n, 3))), 1)
    t = 0.005 * np.arange(n)
    y = yaw_free(x, r1)
    np.testing.assert_array_equal(y[:, 0:6], x[:, 0:6])
    # the network's inputs are unchanged, and the state carries no yaw left to remove
    np.testing.assert_allclose(nn_inputs(y, t, r1, q_ref)[0], nn_inputs(x, t, r1, q_ref)[0],
                               atol=1e-12)
    c, s = yaw_correction(y[:, 6:10], r1)
    np.testing.assert_allclose(c, 1.0, atol=1e-12)
    np.testing.assert_allclose(s, 0.0, atol=1e-12)
    # the yaw removed was real: the states differ where yaw was drawn
    c0, s0 = yaw_correction(x[:, 6:10], r1)
    assert np.all(np.abs(np.arctan2(s0, c0)) > 0.05)
    # same body z axis (a turn about it), rates turned with it (same magnitude)
    np.testing.assert_allclose(quat_to_rotmat(y[:, 6:10])[:, :, 2],
                               quat_to_rotmat(x[:, 6:10])[:, :, 2], atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(y[:, 10:13], axis=1),
                               np.linalg.norm(x[:, 10:13], axis=1), rtol=1e-12)
