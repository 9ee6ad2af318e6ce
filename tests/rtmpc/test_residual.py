"""A network residual to the expert's nominal (protocol meta.residual, rtmpc.bc): the
artifact's contract, the batched and the runtime forward passes, and the training targets."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from flight_server.control import PolicyRuntime
from hil import synthetic_policy
from protocol import (
    REPO,
    DecodeError,
    decode_policy,
    load_policy,
    load_reference,
    nominal_rows,
    residual_table,
    save_policy,
)
from rtmpc.artifact import build_artifact, unit_quaternions
from rtmpc.imitation import BcConfig, Normalization, Weights, fit


def _residual_artifact(rng: np.random.Generator, aligned: bool = True):  # type: ignore[no-untyped-def]
    ref = load_reference(REPO / "references" / "saccade.npz")
    return ref, dataclasses.replace(synthetic_policy(ref, rng, hidden=16), aligned=aligned,
                                    residual=True)


def _anchored_artifact(rng: np.random.Generator, aligned: bool = True):  # type: ignore[no-untyped-def]
    ref, art = _residual_artifact(rng, aligned)
    k = rng.normal(size=(art.t.size, 3, 13)) * np.array([1e-2, 1e-5, 1e-5])[None, :, None]
    return ref, dataclasses.replace(art, k_mpc=k)


def test_nominal_rows_interpolate_linearly_and_hold_the_ends() -> None:
    table = np.array([[0.0, 10.0], [1.0, 20.0], [3.0, 40.0]])
    rows = nominal_rows(table, 0.5, np.array([-1.0, 0.0, 0.25, 0.5, 0.75, 1.0, 7.0]))
    np.testing.assert_allclose(rows[:, 0], [0.0, 0.0, 0.5, 1.0, 2.0, 3.0, 3.0])
    np.testing.assert_allclose(rows[:, 1], [10.0, 10.0, 15.0, 20.0, 30.0, 40.0, 40.0])


def test_a_residual_artifact_round_trips_as_version_4(tmp_path: Path) -> None:
    _, art = _residual_artifact(np.random.default_rng(1))
    save_policy(tmp_path / "r.npz", art)
    back = load_policy(tmp_path / "r.npz")
    assert back.residual and back.aligned
    import json
    import zipfile
    with zipfile.ZipFile(tmp_path / "r.npz") as zf:
        meta = json.loads(np.load(zf.open("__meta__.npy")).astype(np.uint8).tobytes())
    assert meta["version"] == 4 and meta["residual"] is True
    body = dataclasses.replace(art, aligned=False)
    save_policy(tmp_path / "b.npz", body)
    back = load_policy(tmp_path / "b.npz")
    assert back.residual and not back.aligned


def _with_meta(path: Path, **changes: object) -> bytes:
    """The artifact at `path` with its metadata record's fields set to `changes`."""
    import io
    import json
    with np.load(io.BytesIO(path.read_bytes())) as npz:
        arrays = {k: npz[k] for k in npz.files}
    meta = {**json.loads(arrays["__meta__"].astype(np.uint8).tobytes()), **changes}
    buf = io.BytesIO()
    np.savez(buf, **{**arrays, "__meta__": np.frombuffer(json.dumps(meta).encode(),
                                                         dtype=np.uint8)})
    return buf.getvalue()


def test_a_residual_flag_outside_version_4_is_refused(tmp_path: Path) -> None:
    _, art = _residual_artifact(np.random.default_rng(2))
    save_policy(tmp_path / "r.npz", art)
    for version, residual in ((1, True), (4, False), (3, True)):
        extra = {"aligned": False} if version == 3 else {}
        with pytest.raises(DecodeError):
            decode_policy(_with_meta(tmp_path / "r.npz", version=version, residual=residual,
                                     **extra))


@pytest.mark.parametrize("anchored", [False, True])
@pytest.mark.parametrize("aligned", [True, False])
def test_the_batched_forward_pass_is_the_runtime_one(aligned: bool, anchored: bool) -> None:
    """Weights.__call__ (training, reports) and PolicyRuntime (flight) take the same nominal
    (and the same tangential predictor, anchored). The runtime sees raw inputs: without
    alignment (aligned artifact), or with the body's own q drawn in x_mpc's hemisphere (a
    body-input artifact keeps it as it is)."""
    rng = np.random.default_rng(3)
    ref, art = (_anchored_artifact if anchored else _residual_artifact)(rng, aligned)
    w = Weights.from_artifact(art)
    assert w.norm.nominal is not None
    assert w.norm.nominal.shape[1] == (61 if anchored else 9)
    rt = PolicyRuntime(art, align=False) if aligned else PolicyRuntime(art)
    X = np.zeros((60, 14))
    X[:, 13] = rng.uniform(0.0, ref.duration, 60)
    rows = np.rint(X[:, 13] / art.dt).astype(int)
    X[:, 0:6] = art.x_mpc[rows, 0:6] + rng.normal(scale=0.05, size=(60, 6))
    q = art.x_mpc[rows, 6:10] + rng.normal(scale=0.05, size=(60, 4))
    X[:, 6:10] = q / np.linalg.norm(q, axis=1, keepdims=True)
    X[:, 10:13] = rng.normal(size=(60, 3))
    batched = w(X)
    for k in range(60):
        x = X[k]
        u = rt(x[0:3], x[3:6], x[6:10], x[10:13], float(x[13]))
        np.testing.assert_allclose(u, batched[k], rtol=1e-10, atol=1e-12)


def test_residual_targets_are_the_feedback_about_the_nominal() -> None:
    """Labels u_mpc(t) + K dx: the residual targets are K dx, whatever u_mpc(t) is."""
    rng = np.random.default_rng(4)
    T, dt = 200, 0.01
    t = dt * np.arange(T)
    table = np.zeros((T, 9))
    table[:, 0] = np.sin(t)
    table[:, 3] = np.cos(t)
    table[:, 6] = 7e-3 + 2e-3 * np.sin(5 * t)
    table[:, 7:9] = 1e-6 * np.cos(3 * t)[:, None]
    idx = rng.integers(0, T, 5000)
    X = np.zeros((5000, 14))
    dx = rng.normal(scale=0.01, size=(5000, 6))
    X[:, 0:6] = table[idx, 0:6] + dx
    X[:, 6] = 1.0
    X[:, 13] = t[idx]
    K = rng.normal(size=(3, 6)) * np.array([[1e-2], [1e-5], [1e-5]])
    Y = table[idx, 6:9] + dx @ K.T
    norm = Normalization.fit(X, Y, table, dt)
    Xr, Yr = norm.residual(X, Y)
    assert Yr is not None
    np.testing.assert_allclose(Xr[:, 0:6], dx, atol=1e-12)
    np.testing.assert_allclose(Yr, dx @ K.T, atol=1e-12)
    res = fit(X, Y, idx, BcConfig(hidden=16, epochs=30, patience=30, seed=0, threads=1),
              nominal=(dt, table), progress=False)
    assert res.weights.norm.nominal is not None
    err = np.abs(res.weights(X) - Y).mean(axis=0)
    # the nominal thrust swings by 2e-3 N over the data; the residual fit misses it by far less
    assert err[0] < 2e-4
    with pytest.raises(ValueError):
        Normalization.fit(X, Y, table, 0.0)


def test_build_artifact_refuses_a_network_trained_about_another_nominal() -> None:
    rng = np.random.default_rng(5)
    ref = load_reference(REPO / "references" / "saccade.npz")
    art = synthetic_policy(ref, rng, hidden=8)
    table = residual_table(art.x_mpc, art.u_mpc)
    w = Weights.from_artifact(art)
    good = dataclasses.replace(w, norm=dataclasses.replace(w.norm, nominal=table, dt=art.dt))
    dxp = np.full(12, 0.1)
    built = build_artifact(art.name, good, art.dt, art.x_mpc, art.u_mpc, dxp, {})
    assert built.residual
    bad = dataclasses.replace(w, norm=dataclasses.replace(w.norm, nominal=table + 1e-3,
                                                          dt=art.dt))
    with pytest.raises(ValueError, match="another nominal"):
        build_artifact(art.name, bad, art.dt, art.x_mpc, art.u_mpc, dxp, {})


def test_the_c_export_refuses_a_residual_network(tmp_path: Path) -> None:
    from rtmpc.embedded.export import write_sources
    _, art = _residual_artifact(np.random.default_rng(6))
    with pytest.raises(ValueError, match="residual"):
        write_sources(art, tmp_path / "c")
    assert not (tmp_path / "c").exists()


def test_an_anchored_artifact_round_trips_as_version_5_and_only_so(tmp_path: Path) -> None:
    _, art = _anchored_artifact(np.random.default_rng(7))
    save_policy(tmp_path / "a.npz", art)
    back = load_policy(tmp_path / "a.npz")
    assert back.residual and back.anchored and back.k_mpc is not None
    np.testing.assert_array_equal(back.k_mpc, art.k_mpc)
    assert back.nominal_table.shape == (art.t.size, 61)
    for version, anchored in ((4, True), (5, False)):
        with pytest.raises(DecodeError):
            decode_policy(_with_meta(tmp_path / "a.npz", version=version, anchored=anchored))
    with pytest.raises(ValueError, match="residual"):
        save_policy(tmp_path / "x.npz", dataclasses.replace(art, residual=False))


def test_an_anchored_network_with_a_zero_output_flies_the_tangential_predictor() -> None:
    """Output layer zero: the policy is u_mpc(t) + K(t) (z - x_mpc(t)), the law the
    augmented labels follow, at any state."""
    rng = np.random.default_rng(9)
    _, art = _anchored_artifact(rng)
    w1, b1, w2, b2, w3, b3 = art.weights
    zero = dataclasses.replace(art, weights=(w1, b1, w2, b2, np.zeros_like(w3),
                                             np.zeros_like(b3)),
                               out_mean=np.zeros(3))
    rt = PolicyRuntime(zero, align=False)
    for _ in range(50):
        i = int(rng.integers(0, art.t.size))
        t = float(art.t[i])  # a grid point: no interpolation in the check
        z = art.x_mpc[i] + rng.normal(scale=0.02, size=13)
        u = rt(z[0:3], z[3:6], z[6:10], z[10:13], t)
        expect = art.u_mpc[i] + art.k_mpc[i] @ (z - art.x_mpc[i])
        np.testing.assert_allclose(u, expect, rtol=1e-10, atol=1e-14)


def test_anchored_targets_are_what_the_expert_does_beyond_its_tangential_predictor() -> None:
    """Labels u_mpc + K dz + r: the anchored targets are r; with r = 0 (the augmented
    labels' own law), nothing is left to learn."""
    rng = np.random.default_rng(10)
    _, art = _anchored_artifact(rng)
    table = art.nominal_table
    idx = rng.integers(0, art.t.size, 2000)
    X = np.zeros((2000, 14))
    X[:, 0:13] = art.x_mpc[idx] + rng.normal(scale=0.01, size=(2000, 13))
    X[:, 13] = art.t[idx]
    law = art.u_mpc[idx] + np.einsum("nij,nj->ni", art.k_mpc[idx], X[:, 0:13] - art.x_mpc[idx])
    r = rng.normal(scale=1e-4, size=(2000, 3))
    norm = Normalization.fit(X, law + r, table, art.dt)
    _, Yr = norm.residual(X, law + r)
    np.testing.assert_allclose(Yr, r, atol=1e-12)
    _, Y0 = norm.residual(X, law)
    np.testing.assert_allclose(Y0, 0.0, atol=1e-12)


def test_build_artifact_carries_k_and_checks_it() -> None:
    rng = np.random.default_rng(11)
    _, art = _anchored_artifact(rng)
    k = np.array(art.k_mpc)
    k[3] = np.nan  # a step without a sensitivity: stored as 0
    table = residual_table(unit_quaternions(art.x_mpc), art.u_mpc, k)  # as rtmpc.chain
    w = Weights.from_artifact(art)
    good = dataclasses.replace(w, norm=dataclasses.replace(w.norm, nominal=table, dt=art.dt))
    dxp = np.full(12, 0.1)
    built = build_artifact(art.name, good, art.dt, art.x_mpc, art.u_mpc, dxp, {}, k_mpc=k)
    assert built.anchored and built.k_mpc is not None and np.all(built.k_mpc[3] == 0.0)
    with pytest.raises(ValueError, match="another nominal"):
        build_artifact(art.name, good, art.dt, art.x_mpc, art.u_mpc, dxp, {})
