"""Where a policy's tube is spent on training rigs of the nominal family: the estimate's error
against the true state's own deviation from the tube centre.

Flies the shipped policy of each TRAJ in lockstep with the tube monitor off (so every flight
runs its whole maneuver) on training rigs 0..N-1 (hil.seeds). For each checked x' component
it gives, as fractions of the artifact's half-width dx', the largest level that each of
|x'_est - x'_mpc| (what the monitor sees), |x'_true - x'_mpc| (the state's deviation) and
|x'_est - x'_true| (the estimation error) holds for the monitor's exit_after_s: a monitor
fires where the first exceeds 1. It also prints the estimation error's level in SI units
beside rtmpc.artifact.ESTIMATE_MARGIN. Units: m, m/s, rad, rad/s.

    .venv/bin/python bench/tube_budget.py [--trajectory saccade figure8] [--rigs 8]
                                          [--policies DIR]
    .venv/bin/python bench/tube_budget.py --trajectory figure8 --heldout 44 56 58 59 --expert

--heldout K...: held-out rigs 1000+K with their held-out emulator seeds (hil.seeds), the
flights `rtmpc heldout` flew: for diagnosing a failure after the evaluation, never for
choosing what is trained or shipped.
"""

from __future__ import annotations

import argparse
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from flight_server.control import COMPONENTS, align, load_controller_config, tube_coordinates
from hil.evaluate import fly
from hil.seeds import HELDOUT_RIGS, HELDOUT_SEEDS, TRAINING_RIGS, check_heldout, check_training
from protocol import REPO, load_policy, load_reference
from rtmpc.artifact import ESTIMATE_MARGIN

SEED = 400
"""First emulator seed (training seeds, apart from the held-out evaluation's)."""
AIRBORNE_M = 0.01


def held_level(a: np.ndarray, n: int) -> np.ndarray:
    """max over t of the running minimum over n samples of a (M, 12): the largest level a
    component holds for n consecutive samples (12,)."""
    if a.shape[0] < n:
        return np.zeros(a.shape[1])
    w = np.lib.stride_tricks.sliding_window_view(a, n, axis=0)
    return np.max(np.min(w, axis=-1), axis=0)


def tracking_xprime(f: Any, pol: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Trajectory time t (M,) and x' (M, 12) of the estimate and of the true state over the
    TRACKING ticks of lockstep flight `f` (hil.evaluate.Flight), rates aligned to the
    policy artifact's r1_mpc."""
    rows, x = f.result.rows, f.result.x
    idx = [k for k, r in enumerate(rows) if str(r["mode"]).startswith("TRACKING")]
    if not idx:
        return np.zeros(0), np.zeros((0, 12)), np.zeros((0, 12))
    tr = [rows[k] for k in idx]
    t = np.array([r["t_traj"] for r in tr], dtype=float)
    i = np.clip(np.round(t / pol.dt).astype(int), 0, pol.t.size - 1)
    r1 = pol.r1_mpc[i]
    p, v, q, w = (np.array([r[k] for r in tr], dtype=float)
                  for k in ("est_p", "est_v", "est_q", "est_omega"))
    _, w_est, _ = align(q, w, r1)
    xt = x[idx]
    _, w_true, _ = align(xt[:, 6:10], xt[:, 10:13], r1)
    return (t, tube_coordinates(p, v, q, w_est),
            tube_coordinates(xt[:, 0:3], xt[:, 3:6], xt[:, 6:10], w_true))


def flight(traj: str, rig: int, seed: int, expert: bool = False,
           config: str | None = None, ancillary: str | None = None,
           policies: str | None = None, scenario: str = "nominal") -> dict[str, Any]:
    """Levels (12,) of one tube-off flight, in half-widths and SI, and its RMS and success.
    expert: the NMPC expert flies in the policy's slot instead of the policy; ancillary: the
    tangential predictor u_mpc + K dx of that expert demonstration folder does (what the
    policy's labels are, rtmpc.evaluation.ancillary); policies: the folder of the policy
    (default: the shipped policies/); scenario: the emulator scenario the rig family is
    drawn from."""
    ref = load_reference(REPO / "references" / f"{traj}.npz")
    pol = load_policy(Path(policies or REPO / "policies") / f"{traj}.npz")
    controller: Any = None
    if expert:
        from robot_model import load_robot_params
        from rtmpc.expert import Nmpc, NmpcController, load_nmpc_config  # casadi: expert only
        nmpc = Nmpc(load_nmpc_config(), load_robot_params())
        controller = lambda _c: NmpcController(nmpc, ref)  # noqa: E731
    elif ancillary:
        from rtmpc.evaluation.ancillary import load_ancillary  # casadi: offline package
        law = load_ancillary(ancillary)
        controller = lambda _c: law  # noqa: E731
    extra: dict[str, Any] = {} if config is None else {"config": Path(config)}
    f = fly(ref, policy=pol, seed=seed, rig_seed=rig, tube=False, controller=controller,
            scenario=scenario, **extra)
    t, est, true = tracking_xprime(f, pol)
    xc = np.stack([np.interp(t, pol.t, pol.xp_mpc[:, k]) for k in range(12)], axis=1)
    air = xc[:, 2] >= AIRBORNE_M
    dt = float(np.median(np.diff(t))) if t.size > 1 else 1e-3
    n = max(1, round(load_controller_config().tube.exit_after_s / dt))
    est, true, xc = est[air], true[air], xc[air]
    return {"rig": rig, "seen": held_level(np.abs(est - xc), n) / pol.dxp,
            "true": held_level(np.abs(true - xc), n) / pol.dxp,
            "error": held_level(np.abs(est - true), n) / pol.dxp,
            "error_si": held_level(np.abs(est - true), n),
            "rms_cm": float(f.metrics.get("rms_position_cm", np.nan)),
            "ok": bool(f.metrics.get("success", False))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trajectory", nargs="+", default=["saccade"])
    ap.add_argument("--rigs", type=int, default=8)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--config", default=None,
                    help="the server and emulator configuration (default: configs/emulator.toml)")
    ap.add_argument("--ancillary", default=None, metavar="DEMO_DIR",
                    help="the tangential predictor of this expert demonstration flies instead")
    ap.add_argument("--expert", action="store_true",
                    help="the NMPC expert in the policy's slot instead of the policy")
    ap.add_argument("--policies", default=None, metavar="DIR",
                    help="the policies' folder (default: policies/)")
    ap.add_argument("--scenario", default="nominal",
                    help="the emulator scenario whose rig family is flown (default: nominal)")
    ap.add_argument("--heldout", type=int, nargs="+", default=None, metavar="K",
                    help="fly held-out rigs 1000+K instead (diagnosis of a held-out failure)")
    args = ap.parse_args()
    if args.heldout:
        rigs = [HELDOUT_RIGS[k] for k in args.heldout]
        seeds = [HELDOUT_SEEDS[k] for k in args.heldout]
        for r, s in zip(rigs, seeds, strict=True):
            check_heldout(r, s)
        where = "held-out rigs " + " ".join(str(r) for r in rigs) + " (diagnosis only)"
    else:
        rigs = list(TRAINING_RIGS[:args.rigs])
        seeds = [SEED + k for k in range(args.rigs)]
        check_training(list(rigs), seeds)
        where = f"training rigs 0-{args.rigs - 1}"
    ignore = set(load_controller_config().tube.ignore)
    checked = [k for k, c in enumerate(COMPONENTS) if c not in ignore]
    with ProcessPoolExecutor(args.workers) as ex:
        jobs = {tr: [ex.submit(flight, tr, r, s, args.expert, args.config,
                               args.ancillary, args.policies, args.scenario)
                     for r, s in zip(rigs, seeds, strict=True)] for tr in args.trajectory}
        for tr, fs in jobs.items():
            res = [f.result() for f in fs]
            who = ("expert" if args.expert else "tangential predictor" if args.ancillary
                   else "policy")
            print(f"\n{tr} ({who}, {args.scenario}): {where}, tube off; levels held "
                  "for exit_after_s, in half-widths (max over rigs)")
            would = [r["rig"] for r in res if np.max(r["seen"][checked]) > 1.0]
            print(f"  monitor would fire on {len(would)}/{len(res)} rigs {would}; "
                  f"completed {sum(r['ok'] for r in res)}/{len(res)}, RMS "
                  + " ".join(f"{r['rms_cm']:.2f}" for r in res))
            print(f"  {'x_prime':>8} {'seen':>6} {'true':>6} {'error':>6} "
                  f"{'err SI':>9} {'margin':>8}")
            for k in checked:
                print(f"  {COMPONENTS[k]:>8} {max(r['seen'][k] for r in res):6.2f} "
                      f"{max(r['true'][k] for r in res):6.2f} "
                      f"{max(r['error'][k] for r in res):6.2f} "
                      f"{max(r['error_si'][k] for r in res):9.4g} {ESTIMATE_MARGIN[k]:8.4g}")
            for r in res:
                if r["rig"] in would:
                    worst = np.argsort(-r["seen"][checked])[:3]
                    print(f"    rig {r['rig']}: " + ", ".join(
                        f"{COMPONENTS[checked[j]]} seen {r['seen'][checked[j]]:.2f} "
                        f"true {r['true'][checked[j]]:.2f} err {r['error'][checked[j]]:.2f}"
                        for j in worst))


if __name__ == "__main__":
    main()
