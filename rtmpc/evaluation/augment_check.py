"""How much of the augmented labels no network input can explain, per trajectory.

    rtmpc augment-check [TRAJ ...] [--runs runs] [--every 7] [--samples 100]

For each trajectory with a cached expert demonstration (runs/expert-NAME-*/demo.npz, with K)
and tube (runs/tube-NAME-*-s0/tube.npz), the augmented set is drawn twice, with tilt-only
attitude draws (rtmpc.augment, what training uses) and with yaw drawn too (the former
sampling). Within each demonstration step the labels are fitted by least squares as an affine
function of the 13 state inputs (normalised over the set); the mean squared remainder is the
part of the label variance that is not even locally a function of what the network sees (the
labels are affine in the full state before the NN-frame alignment, so only the alignment and
the projection onto U_mpc can leave a remainder). Printed per output [F, tau_x_nn, tau_y_nn]
as a fraction of the label variance.
"""

from __future__ import annotations

import glob
from pathlib import Path

import numpy as np

from robot_model import load_robot_params
from rtmpc.expert import input_scale
from rtmpc.imitation import AugmentConfig
from rtmpc.imitation.augment import augment
from rtmpc.problem import default_sets


def unexplained(X: np.ndarray, Y: np.ndarray, step: np.ndarray) -> tuple[np.ndarray,
                                                                         np.ndarray]:
    """(within-step variance (3,), within-step affine-fit remainder (3,)) of Y (N, 3) over
    X[:, :13], both as fractions of Y's variance over the whole set."""
    Yn = (Y - Y.mean(axis=0)) / np.maximum(Y.std(axis=0), 1e-300)
    Xn = (X[:, :13] - X[:, :13].mean(axis=0)) / np.maximum(X[:, :13].std(axis=0), 1e-12)
    var = np.zeros(3)
    rem = np.zeros(3)
    steps = np.unique(step)
    for s in steps:
        m = step == s
        A = np.c_[Xn[m], np.ones(int(m.sum()))]
        coef, *_ = np.linalg.lstsq(A, Yn[m], rcond=None)
        rem += np.mean((Yn[m] - A @ coef) ** 2, axis=0)
        var += Yn[m].var(axis=0)
    return var / steps.size, rem / steps.size


def check(traj: str, runs: Path, every: int, samples: int) -> dict[str, np.ndarray] | None:
    """Remainders of one trajectory with and without yaw draws and the tube folder used (the
    first in name order; None: nothing cached)."""

    demos = sorted(glob.glob(str(runs / f"expert-{traj}-*" / "demo.npz")))
    tubes = sorted(glob.glob(str(runs / f"tube-{traj}-*-s0" / "tube.npz")))
    if not demos or not tubes:
        return None
    with np.load(demos[0]) as z:
        t, x, u, K = z["t"], z["x_mpc"], z["u_mpc"], z["K"]
    with np.load(tubes[0]) as z:
        dx = z["dx"]
    params = load_robot_params()
    sets = default_sets(params)
    sub = slice(0, t.size, every)
    out: dict[str, np.ndarray] = {"tube": np.array(Path(tubes[0]).parent.name)}
    for name, yaw in (("tilt", False), ("yaw", True)):
        d = augment(t[sub], x[sub], u[sub], K[sub], dx, (sets.u_mpc.G, sets.u_mpc.h),
                    input_scale(params), AugmentConfig(samples, 0, yaw=yaw),
                    include_demo=False)
        out[f"{name}_var"], out[name] = unexplained(d.X, d.Y, d.step)
    return out
