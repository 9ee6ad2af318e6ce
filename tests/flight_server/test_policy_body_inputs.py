"""Policies without the frame alignment (artifact version 3, meta.aligned false): the network
sees the body's attitude and yaw; the runtime, the training conventions and the file format
agree on it."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from flight_server.control import PolicyRuntime, align, same_hemisphere
from protocol import DecodeError, PolicyArtifact, load_policy, save_policy
from robot_model import quat_normalize
from rtmpc.imitation import DaggerConfig, body_x_axes, nn_inputs, outputs_to_nn
from tests.flight_server.test_policy import make_artifact


def plain(art: PolicyArtifact, p: np.ndarray, v: np.ndarray, q: np.ndarray, w: np.ndarray,
          t: float) -> np.ndarray:
    """The MLP on body inputs: q in the expert's hemisphere at the nearest sample, omega as
    measured, body torques out."""
    tc = min(max(t, 0.0), float(art.t[-1]))
    q_mpc = art.x_mpc[int(np.argmin(np.abs(art.t - tc))), 6:10]
    qh = q if q @ q_mpc >= 0 else -q
    w1, b1, w2, b2, w3, b3 = art.weights
    xn = (np.concatenate((p, v, qh, w, [tc])) - art.in_mean) / art.in_std
    h = np.tanh(w2 @ np.tanh(w1 @ xn + b1) + b2)
    return art.out_mean + art.out_std * (w3 @ h + b3)


def test_runtime_feeds_body_inputs_and_still_aligns_the_rates_for_the_monitor() -> None:
    rng = np.random.default_rng(3)
    art = replace(make_artifact(rng, 16), aligned=False)
    pol = PolicyRuntime(art)
    for _ in range(50):
        p, v = rng.normal(scale=0.2, size=3), rng.normal(size=3)
        q, w = quat_normalize(rng.normal(size=4)), rng.normal(scale=10, size=3)
        t = float(rng.uniform(-0.1, 1.1))
        np.testing.assert_allclose(pol(p, v, q, w, t), plain(art, p, v, q, w, t),
                                   rtol=1e-10, atol=1e-16)
        # the tube monitor's omega_nn is the aligned rate, as for an aligned policy
        r1 = np.array([np.interp(min(max(t, 0), 1.0), art.t, art.r1_mpc[:, k])
                       for k in range(3)])
        _, w_nn, _ = align(q[None], w[None], r1[None])
        np.testing.assert_allclose(pol.omega_nn, w_nn[0], rtol=1e-9, atol=1e-12)


def test_version_3_round_trip_and_consistency(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    art = make_artifact(rng, 8)
    save_policy(tmp_path / "a.npz", art)
    assert load_policy(tmp_path / "a.npz").aligned is True
    save_policy(tmp_path / "b.npz", replace(art, aligned=False))
    back = load_policy(tmp_path / "b.npz")
    assert back.aligned is False
    from protocol.artifacts import _load
    meta, _ = _load((tmp_path / "b.npz").read_bytes(), "policy")
    assert meta["version"] == 3 and meta["aligned"] is False
    # version 3 without aligned false (or aligned false in version 1) is refused
    import io
    import json
    import zipfile

    def rewrite(src: Path, dst: Path, **changes: object) -> None:
        with zipfile.ZipFile(src) as z:
            files = {n: z.read(n) for n in z.namelist()}
        m = json.loads(np.load(io.BytesIO(files["__meta__.npy"])).tobytes())
        m.update(changes)
        buf = io.BytesIO()
        np.save(buf, np.frombuffer(json.dumps(m).encode(), dtype=np.uint8))
        files["__meta__.npy"] = buf.getvalue()
        with zipfile.ZipFile(dst, "w") as z:
            for n, b in files.items():
                z.writestr(n, b)

    rewrite(tmp_path / "b.npz", tmp_path / "c.npz", aligned=True)
    with pytest.raises(DecodeError, match="version 3 or 4 and only"):
        load_policy(tmp_path / "c.npz")
    rewrite(tmp_path / "a.npz", tmp_path / "d.npz", aligned=False)
    with pytest.raises(DecodeError, match="version 3 or 4 and only"):
        load_policy(tmp_path / "d.npz")


def test_training_conventions_without_alignment() -> None:
    rng = np.random.default_rng(5)
    x = rng.normal(size=(40, 13))
    x[:, 6:10] = quat_normalize(x[:, 6:10])
    q_ref = quat_normalize(rng.normal(size=(40, 4)))
    r1 = body_x_axes(q_ref)
    t = np.linspace(0, 1, 40)
    X, rm = nn_inputs(x, t, r1, q_ref, aligned=False)
    np.testing.assert_allclose(X[:, 6:10], same_hemisphere(x[:, 6:10], q_ref), atol=1e-12)
    np.testing.assert_allclose(X[:, 10:13], x[:, 10:13], atol=1e-12)
    np.testing.assert_allclose(rm, np.broadcast_to(np.eye(3), rm.shape), atol=1e-12)
    u = rng.normal(size=(40, 3))
    np.testing.assert_allclose(outputs_to_nn(u, rm), u, atol=1e-15)
    # aligned (the default) differs for yawed states
    Xa, _ = nn_inputs(x, t, r1, q_ref)
    assert np.max(np.abs(Xa[:, 6:10] - X[:, 6:10])) > 0.1
    with pytest.raises(ValueError, match="aligned network"):
        DaggerConfig(align=True, body_inputs=True)
