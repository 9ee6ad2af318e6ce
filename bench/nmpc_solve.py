"""Ancillary NMPC solve time and iterations in closed loop on a saccade-like reference.

Run: .venv/bin/python bench/nmpc_solve.py [--horizon N] [--step S] [--no-sensitivity]
Prints p50 / p99 / max of ipopt's wall time per solve, iterations, the KKT sensitivity time,
and the tracking error. Closed loop on the nominal model at the 0.005 s control step.
"""

from __future__ import annotations

import argparse
import gc
import time
from dataclasses import replace

import numpy as np

from robot_model import load_robot_params, rk4_step
from rtmpc.expert import KktSensitivity, Nmpc, lateral_move_reference, load_nmpc_config


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--horizon", type=int, default=None)
    ap.add_argument("--step", type=float, default=None)
    ap.add_argument("--no-sensitivity", action="store_true")
    a = ap.parse_args()
    params = load_robot_params()
    cfg = load_nmpc_config()
    if a.horizon is not None:
        cfg = replace(cfg, horizon=a.horizon)
    if a.step is not None:
        cfg = replace(cfg, step=a.step)
    ref = lateral_move_reference(params)
    m = Nmpc(cfg, params)
    sens = KktSensitivity(m.problem, cfg.active_tol)
    gc.collect()
    gc.freeze()
    x = ref.x[0].copy()
    times, iters, ktimes, errs = [], [], [], []
    fails = 0
    for k in range(ref.t.size - 1):
        sol = m.solve(x, float(ref.t[k]), ref)
        if k > 0:  # the first (cold) solve is reported apart
            times.append(sol.stats.time)
            iters.append(sol.stats.iterations)
        else:
            print(f"cold solve: {1e3 * sol.stats.time:.1f} ms, {sol.stats.iterations} iterations")
        fails += not sol.stats.success
        if not a.no_sensitivity:
            t0 = time.perf_counter()
            sens(sol)
            ktimes.append(time.perf_counter() - t0)
        x = rk4_step(x, sol.u0, 0.005, params)
        errs.append(np.linalg.norm(x[0:3] - ref.x[k + 1, 0:3]))
    tm = 1e3 * np.asarray(times)
    it = np.asarray(iters)
    print(f"N = {cfg.horizon}, step = {cfg.step} s, {tm.size} warm solves, {fails} failed")
    print(f"solve ms: p50 {np.median(tm):.2f}  p99 {np.percentile(tm, 99):.2f}  "
          f"max {tm.max():.2f}")
    print(f"iterations: p50 {np.median(it):.0f}  p99 {np.percentile(it, 99):.0f}  "
          f"max {it.max()}")
    if ktimes:
        kt = 1e3 * np.asarray(ktimes)
        print(f"sensitivity ms: p50 {np.median(kt):.2f}  p99 {np.percentile(kt, 99):.2f}")
    e = 100 * np.asarray(errs)
    print(f"position error cm: rms {np.sqrt(np.mean(e**2)):.3f}  max {e.max():.3f}")
    print(f"peak reference speed {np.abs(ref.x[:, 3]).max():.2f} m/s")


if __name__ == "__main__":
    main()
