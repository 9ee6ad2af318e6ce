"""The UKF's estimation error in the tube monitor's coordinates, on the rig as written and on
training rigs of the nominal family.

Flies the shipped policy of TRAJ in lockstep with the tube monitor off (so every flight runs
its whole maneuver), on the rig as written and on training rigs 0..N-1 (hil.seeds), and
prints per x' component the 99th percentile of |x'_est - x'_true| while TRACKING, beside
rtmpc.artifact.ESTIMATE_MARGIN (the margin the monitor adds for estimation error, measured on
the rig as written). Units: m, m/s, rad, rad/s.

    .venv/bin/python bench/estimate_error.py [--trajectory saccade] [--rigs 8]
"""

from __future__ import annotations

import argparse

import numpy as np
from tube_budget import tracking_xprime

from hil.evaluate import fly
from hil.seeds import TRAINING_RIGS, check_training
from protocol import REPO, load_policy, load_reference
from rtmpc.artifact import ESTIMATE_MARGIN

NAMES = ("px", "py", "pz", "vx", "vy", "vz", "th1", "th2", "th3", "wx", "wy", "wz")
SEED = 300
"""First emulator seed (training seeds: apart from the held-out evaluation's)."""


def errors(traj: str, rig: int | None, seed: int) -> np.ndarray:
    """|x'_est - x'_true| (M, 12) over the TRACKING ticks of one flight."""
    ref = load_reference(REPO / "references" / f"{traj}.npz")
    pol = load_policy(REPO / "policies" / f"{traj}.npz")
    f = fly(ref, policy=pol, seed=seed, rig_seed=rig, tube=False)
    _, est, true = tracking_xprime(f, pol)
    return np.abs(est - true)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trajectory", default="saccade")
    ap.add_argument("--rigs", type=int, default=8)
    args = ap.parse_args()
    rigs: list[int | None] = list(TRAINING_RIGS[:args.rigs])
    check_training([None, *rigs], [SEED + k for k in range(args.rigs + 1)])
    nominal = errors(args.trajectory, None, SEED)
    family = np.concatenate([errors(args.trajectory, r, SEED + 1 + k)
                             for k, r in enumerate(rigs)])
    p_nom = np.percentile(nominal, 99, axis=0)
    p_fam = np.percentile(family, 99, axis=0)
    print(f"{args.trajectory}: p99 |x'_est - x'_true| while TRACKING, rig as written vs "
          f"training rigs 0-{args.rigs - 1}")
    print(f"{'x_prime':>8} {'as written':>11} {'family':>11} {'ratio':>6} {'margin':>8}")
    for k, n in enumerate(NAMES):
        print(f"{n:>8} {p_nom[k]:11.4g} {p_fam[k]:11.4g} {p_fam[k] / p_nom[k]:6.2f} "
              f"{ESTIMATE_MARGIN[k]:8.4g}")


if __name__ == "__main__":
    main()
