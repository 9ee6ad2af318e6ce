"""Where a behaviour-cloned policy misses its labels along the trajectory.

    rtmpc fit-report RUN_DIR [--policy policy_0.npz] [--bin 0.5]

RUN_DIR is a `rtmpc train` run folder (runs/train-NAME-hN-HASH-sS: dataset.npz, policy_K.npz).
The policy is evaluated on every row of the augmented set and its squared error per output
[F, tau_x_nn, tau_y_nn], divided by the policy's output normalisation (out_std, so 1 is an
error of one label standard deviation), is averaged over the rows whose trajectory time (the
network's last input) falls in each `--bin` s; printed as a table with the whole set's mean.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protocol import PhaseMap
from rtmpc.imitation import Weights, phased

OUTPUTS = ("F", "tau_x_nn", "tau_y_nn")


@dataclass(frozen=True)
class FitReport:
    """t0 (B,) bin starts (s); error (B, 3) mean normalised squared error per output in each
    bin (NaN where no row falls); overall (3,) the same over every row; rows (B,) per bin."""

    t0: np.ndarray
    error: np.ndarray
    overall: np.ndarray
    rows: np.ndarray


def fit_report(w: Weights, X: np.ndarray, Y: np.ndarray, bin_s: float = 0.5,
               chunk: int = 50_000, phase: PhaseMap | None = None) -> FitReport:
    """The report of policy `w` on inputs X (N, 14) against labels Y (N, 3), binned by the
    trajectory time X[:, 13]; phase: the policy's time map (its network sees phase(t))."""
    if bin_s <= 0:
        raise ValueError(f"bin must be > 0 s, got {bin_s}")
    if X.ndim != 2 or X.shape[1] != 14 or Y.shape != (X.shape[0], 3):
        raise ValueError(f"X (N, 14) and Y (N, 3) expected, got {X.shape} and {Y.shape}")
    Xn = phased(X, phase)
    P = np.concatenate([w(Xn[i:i + chunk]) for i in range(0, len(X), chunk)]) if len(X) \
        else np.zeros((0, 3))
    E = ((P - Y) / w.norm.out_std) ** 2
    t = X[:, 13]
    k = np.floor((t - t.min()) / bin_s).astype(int) if len(t) else np.zeros(0, int)
    nb = int(k.max()) + 1 if len(k) else 0
    rows = np.bincount(k, minlength=nb)
    err = np.full((nb, 3), np.nan)
    for j in range(3):
        s = np.bincount(k, E[:, j], minlength=nb)
        err[:, j] = np.where(rows > 0, s / np.maximum(rows, 1), np.nan)
    t0 = (t.min() if len(t) else 0.0) + bin_s * np.arange(nb)
    return FitReport(t0=t0, error=err, overall=E.mean(axis=0) if len(E) else np.full(3, np.nan),
                     rows=rows)


def format_report(r: FitReport, bin_s: float) -> str:
    lines = ["| t (s) | rows | " + " | ".join(OUTPUTS) + " |", "|---|---|---|---|---|"]
    for t0, n, e in zip(r.t0, r.rows, r.error, strict=True):
        lines.append(f"| {t0:.1f}-{t0 + bin_s:.1f} | {n} | " +
                     " | ".join(f"{x:.4f}" for x in e) + " |")
    lines.append("| all | " + str(int(r.rows.sum())) + " | " +
                 " | ".join(f"{x:.4f}" for x in r.overall) + " |")
    return "\n".join(lines)
