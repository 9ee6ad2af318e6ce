"""Behaviour cloning of the expert (Methods, "Imitation learning of neural network controller").

An MLP with two hidden layers of equal size (8-128), tanh or relu, maps the normalised input
[p, v, q_nn, omega_nn, t] (14) to the normalised output [F, tau_x_nn, tau_y_nn] (3). The
normalisation is fitted on the data (with floors on the spread, so a component that is
constant in the data, e.g. y on an xz-plane trajectory, is not blown up by a tiny std), the
loss is the MSE in normalised outputs, the optimiser Adam, and training stops early when the
validation loss has not improved for `patience` epochs (the best weights are kept). Torch runs
on the CPU, seeded, with few threads.

A residual network (Normalization.nominal, protocol.artifacts meta.residual) sees p and v as
their differences from the expert's nominal p_mpc(s), v_mpc(s) and adds its output to
u_mpc(s), s its time input: it learns the ancillary feedback about the nominal instead of the
nominal command itself. An anchored one (a nominal table with [x_mpc, K] after [p, v, u],
protocol.anchor_command) adds K(s) (z - x_mpc(s)) as well, z the state input: it learns only
what the expert does beyond its tangential predictor, the law its augmented labels follow.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from tqdm import tqdm

from protocol import anchor_command, nominal_rows, residual_table

# smallest std per input, in the input's units: 1 cm, 5 cm/s, 0.02 (quaternion), 0.2 rad/s,
# 0.1 s; and per output: 1 % of the weight-scale force, ~1e-7 N m (assumed: well below what
# the data spread is on any library trajectory, well above round-off)
IN_STD_FLOOR = np.array([0.01] * 3 + [0.05] * 3 + [0.02] * 4 + [0.2] * 3 + [0.1])
OUT_STD_FLOOR = np.array([1e-4, 1e-7, 1e-7])


@dataclass(frozen=True)
class Normalization:
    """in_mean, in_std (14,); out_mean, out_std (3,): x_n = (x - m) / s, u = m + s y.

    nominal (T, 9) [p_mpc, v_mpc, u_mpc] on the grid dt * arange(T) (s), or None: with it the
    network is residual (module docstring); the means and spreads are those of the residual
    inputs and outputs."""

    in_mean: np.ndarray
    in_std: np.ndarray
    out_mean: np.ndarray
    out_std: np.ndarray
    nominal: np.ndarray | None = None
    dt: float = 0.0

    @staticmethod
    def fit(X: np.ndarray, Y: np.ndarray, nominal: np.ndarray | None = None,
            dt: float = 0.0) -> Normalization:
        """Fitted on raw X (N, 14), Y (N, 3); residual about `nominal` when given."""
        if nominal is not None and dt <= 0:
            raise ValueError("a residual normalisation needs the nominal's grid step dt > 0")
        Xr, Yr = _residual(X, Y, nominal, dt)
        return Normalization(Xr.mean(axis=0), np.maximum(Xr.std(axis=0), IN_STD_FLOOR),
                             Yr.mean(axis=0), np.maximum(Yr.std(axis=0), OUT_STD_FLOOR),
                             nominal, dt)

    def residual(self, X: np.ndarray, Y: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray | None]:
        """The network's raw inputs and targets: X (N, 14), Y (N, 3) as they are, or about
        the nominal at each row's time input X[:, 13] (copies)."""
        return _residual(X, Y, self.nominal, self.dt)


def _residual(X: np.ndarray, Y: np.ndarray | None, nominal: np.ndarray | None,
              dt: float) -> tuple[np.ndarray, Any]:
    if nominal is None:
        return X, Y
    rows = nominal_rows(nominal, dt, X[:, 13])
    Xr = np.array(X, dtype=float)
    Xr[:, 0:6] -= rows[:, 0:6]
    return Xr, None if Y is None else np.asarray(Y, dtype=float) - anchor_command(rows, X)


@dataclass(frozen=True)
class BcConfig:
    """hidden: width of both hidden layers. epochs / patience: the paper's 300-600 / 30-60.
    batch: minibatch rows; lr: Adam step; val_fraction: share of the demonstration steps held
    out for validation (whole steps, so neighbouring samples do not leak); max_seconds: wall
    budget (None: none); threads: torch CPU threads."""

    hidden: int = 128
    activation: str = "tanh"
    epochs: int = 400
    patience: int = 40
    batch: int = 1024
    lr: float = 3e-3
    lr_final: float = 1e-4
    val_fraction: float = 0.1
    seed: int = 0
    max_seconds: float | None = None
    threads: int = 2


@dataclass(frozen=True)
class Weights:
    """Numpy weights w1 (n, 14), b1, w2 (n, n), b2, w3 (3, n), b3 and the normalisation."""

    layers: tuple[np.ndarray, ...]
    norm: Normalization
    activation: str

    @classmethod
    def from_artifact(cls, a: Any) -> Weights:
        """The weights and normalisation of a protocol PolicyArtifact."""
        nominal = residual_table(a.x_mpc, a.u_mpc, getattr(a, "k_mpc", None)) \
            if getattr(a, "residual", False) else None
        return cls(tuple(a.weights), Normalization(a.in_mean, a.in_std, a.out_mean, a.out_std,
                                                   nominal, a.dt if nominal is not None
                                                   else 0.0), a.activation)

    @property
    def hidden(self) -> int:
        return int(self.layers[0].shape[0])

    def __call__(self, X: np.ndarray) -> np.ndarray:
        """Batched forward pass: X (N, 14) raw inputs -> (N, 3) raw outputs."""
        w1, b1, w2, b2, w3, b3 = self.layers
        act = np.tanh if self.activation == "tanh" else (lambda a: np.maximum(a, 0.0))
        n = self.norm
        rows = None if n.nominal is None else nominal_rows(n.nominal, n.dt, X[:, 13])
        Xr = X if rows is None else np.concatenate((X[:, 0:6] - rows[:, 0:6], X[:, 6:]),
                                                    axis=1)
        z = (Xr - n.in_mean) / n.in_std
        y = n.out_mean + n.out_std * (act(act(z @ w1.T + b1) @ w2.T + b2) @ w3.T + b3)
        return y if rows is None else y + anchor_command(rows, X)


@dataclass(frozen=True)
class FitResult:
    weights: Weights
    epochs: int
    best_epoch: int
    train_loss: float
    val_loss: float
    seconds: float
    history: list[tuple[float, float]] = field(default_factory=list)


def _torch(threads: int) -> Any:
    import torch  # torch: loaded only when a network is trained

    torch.set_num_threads(max(1, threads))
    return torch


def make_mlp(hidden: int, activation: str, seed: int) -> Any:
    torch = _torch(1)
    torch.manual_seed(seed)
    act = torch.nn.Tanh if activation == "tanh" else torch.nn.ReLU
    return torch.nn.Sequential(torch.nn.Linear(14, hidden), act(),
                               torch.nn.Linear(hidden, hidden), act(),
                               torch.nn.Linear(hidden, 3)).float()


def _load_weights(model: Any, w: Weights) -> None:
    torch = _torch(1)
    lin = [m for m in model if isinstance(m, torch.nn.Linear)]
    with torch.no_grad():
        for k, m in enumerate(lin):
            m.weight.copy_(torch.from_numpy(np.asarray(w.layers[2 * k], dtype=np.float32)))
            m.bias.copy_(torch.from_numpy(np.asarray(w.layers[2 * k + 1], dtype=np.float32)))


def _export(model: Any, norm: Normalization, activation: str) -> Weights:
    torch = _torch(1)
    lin = [m for m in model if isinstance(m, torch.nn.Linear)]
    layers: list[np.ndarray] = []
    for m in lin:
        layers += [m.weight.detach().numpy().astype(np.float64),
                   m.bias.detach().numpy().astype(np.float64)]
    return Weights(tuple(layers), norm, activation)


def split_steps(step: np.ndarray, frac: float, rng: np.random.Generator) -> np.ndarray:
    """Boolean validation mask holding out a fraction `frac` of the distinct steps."""
    uniq = np.unique(step)
    n_val = max(1, round(frac * uniq.size)) if uniq.size > 1 and frac > 0 else 0
    val_steps = rng.choice(uniq, size=n_val, replace=False) if n_val else np.array([], int)
    return np.isin(step, val_steps)


def fit(X: np.ndarray, Y: np.ndarray, step: np.ndarray, cfg: BcConfig, *,
        init: Weights | None = None, norm: Normalization | None = None,
        nominal: tuple[float, np.ndarray] | None = None,
        progress: bool | str = True) -> FitResult:
    """Train (or fine-tune from `init`, keeping its normalisation) on X (N, 14) -> Y (N, 3).

    nominal: (dt, table (T, 9)) to fit a residual network about (Normalization), used when
    neither `init` nor `norm` gives the normalisation. progress: False, True or a tqdm
    description.
    """
    torch = _torch(cfg.threads)

    t_start = time.monotonic()
    rng = np.random.default_rng(cfg.seed)
    if init is not None:
        norm = init.norm
    elif norm is None:
        norm = (Normalization.fit(X, Y) if nominal is None
                else Normalization.fit(X, Y, nominal[1], nominal[0]))
    val = split_steps(step, cfg.val_fraction, rng)
    Xr, Yr = norm.residual(X, Y)
    Xn = (Xr - norm.in_mean) / norm.in_std
    Yn = (Yr - norm.out_mean) / norm.out_std
    Xn, Yn = Xn.astype(np.float32), Yn.astype(np.float32)
    xt, yt = torch.from_numpy(Xn[~val]), torch.from_numpy(Yn[~val])
    xv, yv = torch.from_numpy(Xn[val]), torch.from_numpy(Yn[val])
    if xv.shape[0] == 0:
        xv, yv = xt, yt
    hidden = cfg.hidden if init is None else init.hidden
    act = cfg.activation if init is None else init.activation
    model = make_mlp(hidden, act, cfg.seed)
    if init is not None:
        _load_weights(model, init)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    gamma = (cfg.lr_final / cfg.lr) ** (1.0 / max(cfg.epochs, 1))
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, gamma)
    gen = torch.Generator().manual_seed(cfg.seed)
    n = xt.shape[0]

    def vloss() -> float:
        with torch.no_grad():
            return float(torch.mean((model(xv) - yv) ** 2))

    best = vloss()
    best_state = {k: v.clone() for k, v in model.state_dict().items()}
    best_epoch, since, hist = 0, 0, []
    tl = math.nan
    bar = tqdm(range(1, cfg.epochs + 1), desc=progress if isinstance(progress, str) else "bc",
               unit="epoch", disable=progress is False, leave=False)
    epoch = 0
    for epoch in bar:
        perm = torch.randperm(n, generator=gen)
        tot = 0.0
        for i in range(0, n, cfg.batch):
            idx = perm[i:i + cfg.batch]
            opt.zero_grad()
            loss = torch.mean((model(xt[idx]) - yt[idx]) ** 2)
            loss.backward()
            opt.step()
            tot += loss.item() * idx.shape[0]
        sched.step()
        tl = tot / max(n, 1)
        vl = vloss()
        hist.append((tl, vl))
        if vl < best:
            best, best_epoch, since = vl, epoch, 0
            best_state = {k: v.clone() for k, v in model.state_dict().items()}
        else:
            since += 1
        bar.set_postfix(train=f"{tl:.2e}", val=f"{vl:.2e}", best=best_epoch)
        if since >= cfg.patience:
            break
        if cfg.max_seconds is not None and time.monotonic() - t_start > cfg.max_seconds:
            break
    bar.close()
    model.load_state_dict(best_state)
    return FitResult(weights=_export(model, norm, act), epochs=epoch, best_epoch=best_epoch,
                     train_loss=tl, val_loss=best, seconds=time.monotonic() - t_start,
                     history=hist)
