"""Sampling augmentation (Methods, "Data augmentation via parametric sensitivities").

From one expert demonstration (x_mpc_t, u_mpc_t, K_t at every 0.005 s step) and its tube
half-widths dx (13), N_k states per step are drawn inside the tube around x_mpc_t and labelled
with the tangential predictor

    u_aug = clip(u_mpc_t + K_t (x_aug - x_mpc_t), U_mpc),

clip being the Euclidean projection (in the scaled input [F / m g, tau_x / (m g l_x),
tau_y / (m g l_y)]) onto the actuator polytope U_mpc = {u : G u <= h}. Positions, velocities
and rates are drawn uniformly in their tube box; the attitude is x_mpc's quaternion times a
small tilt, a body rotation about body x and y (renormalised), the rotation vector uniform in
+-2 dq (dq the quaternion vector-part half-widths of dx; the half angle is the vector part for
small rotations), shrunk where needed so the quaternion stays inside its dx box. Heights are
kept on or above the floor.

No rotation about body z is drawn, although the tube is wide in yaw (the robot cannot control
it): the network sees the attitude aligned to the expert's body x-axis (below), so a yaw
offset changes nothing it sees but omega_nn, and the label K dx of a yawed state is the
expert's first-order response to it, not a function of the network's inputs. Measured
(`rtmpc augment-check`): with yaw drawn, 2-11 % of the torque labels' variance
within a step was no function of the inputs (a floor under every fit's loss: figure 8 11 %,
x-shape 5 %, saccade 2 %); tilt-only draws leave < 0.1 %.

Network inputs and outputs follow the flight server's conventions exactly
(flight_server.policy, flight_server.alignment): input [p, v, q_nn, omega_nn, t] (14) with
q_nn, omega_nn aligned to the expert's body x-axis r1_mpc(t) and q_nn put in the hemisphere of
the expert's quaternion at t; output [F, tau_x_nn, tau_y_nn] with the torques in the NN frame.
"""

from __future__ import annotations

import itertools
import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flight_server.control import align, same_hemisphere
from robot_model import NU, NX, quat_exp, quat_mul, quat_to_rotmat


@dataclass(frozen=True)
class AugmentConfig:
    """samples_per_step: N_k (paper: 100-200). seed: the sampling seed. tube_scale: factor on
    the tube half-widths used as the sampling box (1 = the Monte-Carlo tube). yaw: also draw
    rotations about body z (the former sampling, kept for rtmpc.augment_check). wide_scale,
    wide_share: with wide_scale > 1, that share of each step's N_k is drawn in the box
    wide_scale x as wide instead (states the closed loop on a rig reaches beyond a tube of
    few rollouts; labelled by the same tangential predictor)."""

    samples_per_step: int = 100
    seed: int = 0
    tube_scale: float = 1.0
    yaw: bool = False
    wide_scale: float = 1.0
    wide_share: float = 0.5

    def __post_init__(self) -> None:
        if self.wide_scale < 1.0 or not 0.0 <= self.wide_share <= 1.0:
            raise ValueError(f"augment: wide_scale >= 1 and wide_share in [0, 1], got "
                             f"{self.wide_scale}, {self.wide_share}")

    @property
    def wide_samples(self) -> int:
        """Samples per step drawn in the wide box (0 unless wide_scale > 1)."""
        if self.wide_scale <= 1.0:
            return 0
        return round(self.samples_per_step * self.wide_share)


@dataclass(frozen=True)
class Dataset:
    """State-action pairs in network conventions. X (N, 14) = [p, v, q_nn, omega_nn, t];
    Y (N, 3) = [F, tau_x_nn, tau_y_nn]; step (N,) the demonstration step each row belongs to
    (for splits); meta: seed, config hash and how the set was made."""

    X: np.ndarray
    Y: np.ndarray
    step: np.ndarray
    meta: dict[str, Any]

    @property
    def size(self) -> int:
        return int(self.X.shape[0])

    def save(self, path: str | Path) -> None:
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        blob = np.frombuffer(json.dumps(self.meta, sort_keys=True).encode(), dtype=np.uint8)
        np.savez_compressed(p, X=self.X, Y=self.Y, step=self.step, __meta__=blob)

    @staticmethod
    def load(path: str | Path) -> Dataset:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(z["__meta__"].tobytes().decode())
            return Dataset(X=z["X"], Y=z["Y"], step=z["step"], meta=meta)

    @staticmethod
    def concat(parts: list[Dataset], meta: dict[str, Any] | None = None) -> Dataset:
        return Dataset(X=np.concatenate([d.X for d in parts]),
                       Y=np.concatenate([d.Y for d in parts]),
                       step=np.concatenate([d.step for d in parts]),
                       meta=meta if meta is not None else dict(parts[0].meta))


def body_x_axes(q: np.ndarray) -> np.ndarray:
    """Body x-axis in the world (..., 3) of quaternions (..., 4): r1_mpc of the artifact."""
    return quat_to_rotmat(np.asarray(q, dtype=float))[..., :, 0]


def nn_inputs(x: np.ndarray, t: np.ndarray, r1: np.ndarray,
              q_ref: np.ndarray, aligned: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """(X (N, 14), R_match (N, 3, 3)) for states x (N, 13) at times t (N,) s.

    r1 (N, 3): the expert's body x-axis at t; q_ref (N, 4): the expert's quaternion at t.
    aligned False: the network of a policy artifact that is not aligned (its meta.aligned):
    the body's own q (in q_ref's hemisphere) and omega, R_match the identity.
    """
    if not aligned:
        r1 = body_x_axes(x[:, 6:10])  # aligning each state onto its own heading: identity
    q_nn, w_nn, r_match = align(x[:, 6:10], x[:, 10:13], r1)
    q_nn = same_hemisphere(q_nn, q_ref)
    X = np.concatenate((x[:, 0:6], q_nn, w_nn, np.asarray(t, dtype=float)[:, None]), axis=1)
    return X, r_match


def yaw_free(x: np.ndarray, r1: np.ndarray) -> np.ndarray:
    """States x (N, 13) with the attitude and rates the network sees: the body turned about
    its own z axis onto the expert's body x-axis r1 (N, 3) (flight_server.alignment), so
    q, omega become q_nn, omega_nn and p, v stay. A copy; nn_inputs of it equals nn_inputs of x
    (the alignment of an aligned state is the identity)."""
    q_nn, w_nn, _ = align(x[:, 6:10], x[:, 10:13], r1)
    out = np.array(x, dtype=float, copy=True)
    out[:, 6:10] = q_nn
    out[:, 10:13] = w_nn
    return out


def outputs_to_nn(u: np.ndarray, r_match: np.ndarray) -> np.ndarray:
    """[F, tau_x, tau_y] (N, 3) in the body frame -> [F, tau_x_nn, tau_y_nn] (N, 3)."""
    tau = np.concatenate((u[:, 1:3], np.zeros((u.shape[0], 1))), axis=1)
    tau_nn = np.einsum("nij,nj->ni", r_match, tau)
    return np.concatenate((u[:, 0:1], tau_nn[:, 0:2]), axis=1)


def project_polytope(u: np.ndarray, G: np.ndarray, h: np.ndarray,
                     scale: np.ndarray) -> np.ndarray:
    """Euclidean projection of u (N, 3) onto {G u <= h} in the coordinates u / scale.

    Exact: for each row outside, every active set of 1-3 constraints is tried (their
    equality-constrained projections) and the nearest feasible candidate is kept.
    """
    u = np.asarray(u, dtype=float)
    out = u.copy()
    Gs = G * scale[None, :]  # constraints on v = u / scale
    hn = np.linalg.norm(Gs, axis=1)
    A = Gs / hn[:, None]
    b = h / hn
    v = u / scale
    bad = np.any(v @ A.T > b + 1e-12, axis=1)
    if not np.any(bad):
        return out
    vb = v[bad]
    best = np.full(vb.shape, np.nan)
    best_d = np.full(vb.shape[0], np.inf)
    m = A.shape[0]
    for k in (1, 2, 3):
        for act in itertools.combinations(range(m), k):
            Aa = A[list(act)]
            gram = Aa @ Aa.T
            if abs(np.linalg.det(gram)) < 1e-12:
                continue
            # v* = v - Aa' (Aa Aa')^-1 (Aa v - b_a)
            lam = np.linalg.solve(gram, (vb @ Aa.T - b[list(act)]).T).T
            if np.any(lam < -1e-12, axis=1).all():
                continue
            cand = vb - lam @ Aa
            ok = np.all(cand @ A.T <= b + 1e-9, axis=1) & np.all(lam >= -1e-12, axis=1)
            d = np.sum((cand - vb) ** 2, axis=1)
            take = ok & (d < best_d)
            best[take] = cand[take]
            best_d[take] = d[take]
    if np.any(~np.isfinite(best_d)):
        raise ValueError("projection onto U_mpc failed: empty polytope?")
    out[bad] = best * scale
    return out


def sample_tube_states(x_mpc: np.ndarray, dx: np.ndarray, n: int,
                       rng: np.random.Generator, ground: bool = True,
                       yaw: bool = False) -> np.ndarray:
    """n states per row of x_mpc (T, 13) inside x_mpc +- dx (13,): (T, n, 13). The attitude
    is tilted about body x and y only, unless `yaw` (then also turned about body z)."""
    T = x_mpc.shape[0]
    dx = np.asarray(dx, dtype=float)
    xs = np.repeat(x_mpc[:, None, :], n, axis=1).copy()
    for sl in (slice(0, 3), slice(3, 6), slice(10, 13)):
        xs[:, :, sl] += rng.uniform(-1.0, 1.0, (T, n, sl.stop - sl.start)) * dx[sl]
    dq = dx[6:10]
    bound = 2.0 * np.maximum(dq[1:4], 1e-9)
    if not yaw:
        bound[2] = 0.0  # a tilt: no rotation about body z (see the module docstring)
    rv = rng.uniform(-1.0, 1.0, (T, n, 3)) * bound
    q0 = np.repeat(x_mpc[:, None, 6:10], n, axis=1)
    for _ in range(3):
        q = quat_mul(q0, quat_exp(rv))
        q /= np.linalg.norm(q, axis=-1, keepdims=True)
        q = same_hemisphere(q, q0)
        ratio = np.max(np.abs(q - q0) / np.maximum(dq, 1e-12), axis=-1)
        shrink = np.where(ratio > 1.0, 1.0 / np.maximum(ratio, 1e-12), 1.0)
        if np.all(shrink >= 1.0):
            break
        rv *= 0.999 * shrink[..., None]
    q = quat_mul(q0, quat_exp(rv))
    xs[:, :, 6:10] = same_hemisphere(q / np.linalg.norm(q, axis=-1, keepdims=True), q0)
    if ground:
        np.maximum(xs[:, :, 2], 0.0, out=xs[:, :, 2])
    return xs


def draw_states(x_mpc: np.ndarray, dx: np.ndarray, cfg: AugmentConfig,
                rng: np.random.Generator) -> np.ndarray:
    """cfg.samples_per_step states per row of x_mpc (T, 13): (T, N, 13), the first
    N - cfg.wide_samples in the tube cfg.tube_scale x dx (13,), the rest in the box
    cfg.wide_scale x as wide (sample_tube_states)."""
    m = cfg.wide_samples
    box = cfg.tube_scale * np.asarray(dx, dtype=float)
    xs = sample_tube_states(x_mpc, box, cfg.samples_per_step - m, rng, yaw=cfg.yaw)
    if m:
        xw = sample_tube_states(x_mpc, cfg.wide_scale * box, m, rng, yaw=cfg.yaw)
        xs = np.concatenate((xs, xw), axis=1)
    return xs


def augment(t: np.ndarray, x_mpc: np.ndarray, u_mpc: np.ndarray, K: np.ndarray,
            dx: np.ndarray, u_set: tuple[np.ndarray, np.ndarray], u_scale: np.ndarray,
            cfg: AugmentConfig, *, x_nominal: np.ndarray | None = None,
            meta: dict[str, Any] | None = None, include_demo: bool = True,
            aligned: bool = True) -> Dataset:
    """The augmented dataset of one demonstration (t (T,), x_mpc (T, 13), u_mpc (T, 3),
    K (T, 3, 13)) with tube half-widths dx (13,). Steps whose K is missing (NaN) contribute
    only their demonstration pair. x_nominal (T, 13): the trajectory the policy artifact
    carries (alignment axis and quaternion hemisphere); default x_mpc. aligned: the network's
    conventions (nn_inputs).
    """
    rng = np.random.default_rng(cfg.seed)
    T = t.size
    xn = x_mpc if x_nominal is None else x_nominal
    n = cfg.samples_per_step
    G, h = u_set
    xs = draw_states(x_mpc, dx, cfg, rng)
    good = np.all(np.isfinite(K.reshape(T, -1)), axis=1)
    d = xs - x_mpc[:, None, :]
    Kz = np.where(good[:, None, None], K, 0.0)
    ua = u_mpc[:, None, :] + np.einsum("tij,tnj->tni", Kz, d)
    xs, ua = xs[good].reshape(-1, NX), ua[good].reshape(-1, NU)
    steps = np.repeat(np.nonzero(good)[0], n)
    if include_demo:
        xs = np.concatenate((x_mpc, xs))
        ua = np.concatenate((u_mpc, ua))
        steps = np.concatenate((np.arange(T), steps))
    ua = project_polytope(ua, G, h, u_scale)
    r1 = body_x_axes(xn[:, 6:10])
    X, rm = nn_inputs(xs, t[steps], r1[steps], xn[steps, 6:10], aligned)
    Y = outputs_to_nn(ua, rm)
    info = {"kind": "augmented", "augment": asdict(cfg), "steps": int(T),
            "steps_with_K": int(good.sum()), "rows": int(X.shape[0]), **(meta or {})}
    return Dataset(X=X, Y=Y, step=steps, meta=info)


def demo_dataset(t: np.ndarray, x: np.ndarray, u: np.ndarray, x_nominal: np.ndarray,
                 dt: float, u_set: tuple[np.ndarray, np.ndarray], u_scale: np.ndarray,
                 meta: dict[str, Any] | None = None, aligned: bool = True) -> Dataset:
    """State-action pairs (x (N, 13), u (N, 3) at trajectory times t (N,)) without
    augmentation, in network conventions (nn_inputs, `aligned`); alignment from x_nominal
    (T, 13) sampled every dt."""
    idx = np.clip(np.round(np.asarray(t) / dt).astype(int), 0, x_nominal.shape[0] - 1)
    r1 = body_x_axes(x_nominal[idx, 6:10])
    X, rm = nn_inputs(x, t, r1, x_nominal[idx, 6:10], aligned)
    Y = outputs_to_nn(project_polytope(u, u_set[0], u_set[1], u_scale), rm)
    return Dataset(X=X, Y=Y, step=idx, meta={"kind": "demonstration", "rows": int(t.size),
                                             **(meta or {})})
