"""Policy export: the artifact the flight server loads (protocol.artifacts.PolicyArtifact).

Weights and normalisation from rtmpc.bc; the expert's nominal trajectory (t, x_mpc, u_mpc on
the 0.005 s grid); the tube centre x'_mpc and half-widths dx' for the tube monitor; r1_mpc,
the body x-axis of x_mpc, for frame alignment (dx' grown by the estimation error and the
loop lag the Monte-Carlo tube does not model: ESTIMATE_MARGIN, LAG); provenance (config
hash, seed, package versions, expert solves spent).
"""

from __future__ import annotations

import platform
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from protocol.artifacts import PhaseMap, PolicyArtifact, save_policy
from rtmpc.augment import body_x_axes
from rtmpc.bc import Weights
from rtmpc.tube import to_tube_coordinates

DXP_FLOOR = np.array([1e-3] * 3 + [1e-2] * 3 + [1e-2] * 3 + [0.1] * 3)
"""Smallest tube half-width per x' component (1 mm, 1 cm/s, 0.6 deg, 6 deg/s): a component
the Monte-Carlo tube saw (nearly) constant must not make the monitor fire on estimator noise
(assumed: the UKF's errors are of this order, flight_server.estimator)."""


ESTIMATE_MARGIN = np.array([1e-3] * 3 + [0.03] * 3 + [0.025] * 3 + [1.5, 2.5, 0.8])
"""Added to the Monte-Carlo half-widths dx' in the artifact: the monitor checks the UKF's
estimate, not the true state, so its tube is the true-state tube grown by the estimation error
(per-sample 99th percentile of |x'_est - x'_true| over lockstep saccade flights, nominal
scenario, rounded up: 0.3-0.4 mm, 2 cm/s, 1 deg, 1.0 / 2.0 / 0.5 rad/s; rates are the UKF's
least observed states). Without it a rate component of a few tenths of a rad/s (yaw on an
xz-plane trajectory) fires the fallback on estimator noise alone."""


LAG = 0.020
"""s: the loop lag the Monte-Carlo tube does not see. The tube's rollouts fly the model plant,
where u acts at once on the true state; on the rig (and in the emulator) the robot acts on a
pose ~3 ms old, through a DAC that waits for the next cycle (~1.5 ms on average), a 2.5 ms
actuator delay and a 100 Hz actuator filter (~2.3 ms group delay): ~9 ms before the feedback
itself. Measured: the UKF's body rates of lockstep policy flights (nominal scenario, tube
monitor off, seeds 0-2) match x_mpc's best when x_mpc is delayed by 13-17 ms on the saccade
and 11-23 ms on the flip. A flight that lags the nominal by LAG stays within
max_t |x'_mpc(t) - x'_mpc(t - LAG)| of it, so that envelope is added to the monitor's tube."""


def lag_margin(xp_mpc: np.ndarray, dt: float, lag: float = LAG) -> np.ndarray:
    """max over t of |x'_mpc(t) - x'_mpc(t - lag)| per component (12,), xp_mpc (T, 12)."""
    k = max(1, round(lag / dt))
    if xp_mpc.shape[0] <= k:
        return np.zeros(xp_mpc.shape[1])
    return np.max(np.abs(xp_mpc[k:] - xp_mpc[:-k]), axis=0)


def monitor_half_widths(dxp: np.ndarray, xp_mpc: np.ndarray | None = None,
                        dt: float = 0.005, envelope: np.ndarray | None = None) -> np.ndarray:
    """dx' of the artifact: Monte-Carlo dx' (12,) + ESTIMATE_MARGIN (+ the lag envelope of
    xp_mpc (T, 12) when given), at least DXP_FLOOR and at least `envelope` (12,), the
    expert's own excursions on the emulator (expert_envelope)."""
    lagm = np.zeros(12) if xp_mpc is None else lag_margin(xp_mpc, dt)
    out = np.maximum(np.asarray(dxp, dtype=float) + ESTIMATE_MARGIN + lagm, DXP_FLOOR)
    if envelope is not None:
        out = np.maximum(out, np.asarray(envelope, dtype=float))
    return out


AIRBORNE_M = 0.01
"""m: tube-centre height above which the envelope is measured (the monitor's min_height_m)."""


def expert_envelope(ref: Any, art: PolicyArtifact, seeds: list[int],
                    scenario: str = "nominal") -> np.ndarray:
    """max |x'_est - x'_mpc(t)| (12,) over lockstep flights of the NMPC expert in the policy's
    slot (rtmpc.evaluate, tube monitor off, one flight per seed), while the tube centre of
    `art` is airborne: what the monitor would see of the expert itself on the emulator, where
    the Monte-Carlo tube's model plant has no sensing, delay or actuator lag."""
    from flight_server.alignment import align
    from flight_server.tube import tube_coordinates
    from robot_model.params import load_robot_params
    from rtmpc.evaluate import NmpcController, fly, placeholder_policy
    from rtmpc.nmpc import Nmpc, load_nmpc_config

    nmpc = Nmpc(load_nmpc_config(), load_robot_params())
    env = np.zeros(12)
    for s in seeds:
        f = fly(ref, policy=placeholder_policy(ref),
                controller=lambda _c: NmpcController(nmpc, ref), scenario=scenario, seed=s,
                tube=False)
        rows = [r for r in f.result.rows if str(r["mode"]).startswith("TRACKING")]
        if not rows:
            continue
        t = np.array([r["t_traj"] for r in rows], dtype=float)
        p, v, q, w = (np.array([r[k] for r in rows], dtype=float)
                      for k in ("est_p", "est_v", "est_q", "est_omega"))
        i = np.clip(np.round(t / art.dt).astype(int), 0, art.t.size - 1)
        _, w_nn, _ = align(q, w, art.r1_mpc[i])
        xp = tube_coordinates(p, v, q, w_nn)
        xc = np.stack([np.interp(t, art.t, art.xp_mpc[:, k]) for k in range(12)], axis=1)
        air = xc[:, 2] >= AIRBORNE_M
        if air.any():
            env = np.maximum(env, np.max(np.abs(xp - xc)[air], axis=0))
    return env


def monitor_margins(dxp: np.ndarray, xp_mpc: np.ndarray, dt: float,
                    envelope: np.ndarray | None = None,
                    envelope_seeds: list[int] | None = None) -> dict[str, Any]:
    """The parts of dx' for the artifact's provenance (monitor_margins)."""
    out: dict[str, Any] = {
        "estimate": ESTIMATE_MARGIN.tolist(), "lag_s": LAG,
        "lag": lag_margin(xp_mpc, dt).tolist(), "monte_carlo": np.asarray(dxp).tolist()}
    if envelope is not None:
        out.update(expert_emulator=np.asarray(envelope).tolist(),
                   expert_seeds=list(envelope_seeds or []))
    return out


def package_versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for pkg in ("numpy", "torch", "casadi", "scipy"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "absent"
    return out


def build_artifact(name: str, weights: Weights, dt: float, x_mpc: np.ndarray,
                   u_mpc: np.ndarray, dxp: np.ndarray, provenance: dict[str, Any],
                   envelope: np.ndarray | None = None,
                   envelope_seeds: list[int] | None = None,
                   phase: PhaseMap | None = None, aligned: bool = True) -> PolicyArtifact:
    """The artifact of a policy trained along the nominal x_mpc (T, 13), u_mpc (T, 3);
    envelope (12,): the expert's excursions on the emulator over `envelope_seeds`; phase:
    the time map of the network's input (None: trajectory time); aligned: the network's
    inputs are frame-aligned (False: body attitude and rates, protocol.artifacts)."""
    T = x_mpc.shape[0]
    x = x_mpc.copy()
    x[:, 6:10] /= np.linalg.norm(x[:, 6:10], axis=1, keepdims=True)
    r1 = body_x_axes(x[:, 6:10])
    r1 /= np.linalg.norm(r1, axis=1, keepdims=True)
    n = weights.norm
    xp = to_tube_coordinates(x, x)
    prov = {"versions": package_versions(),
            "monitor_margins": monitor_margins(dxp, xp, dt, envelope, envelope_seeds),
            **provenance}
    return PolicyArtifact(
        name=name, hidden=weights.hidden, activation=weights.activation,
        weights=tuple(np.asarray(w, dtype=float) for w in weights.layers),
        in_mean=n.in_mean.astype(float), in_std=n.in_std.astype(float),
        out_mean=n.out_mean.astype(float), out_std=n.out_std.astype(float), dt=dt,
        t=dt * np.arange(T), x_mpc=x, u_mpc=u_mpc.astype(float),
        xp_mpc=xp, dxp=monitor_half_widths(dxp, xp, dt, envelope),
        r1_mpc=r1, provenance=prov, phase=phase, aligned=aligned)


def export_policy(path: str | Path, art: PolicyArtifact) -> Path:
    p = Path(path)
    save_policy(p, art)
    return p


def refresh_monitor(path: str | Path, expert_seeds: list[int] | None = None,
                    add: bool = False) -> np.ndarray:
    """Re-derive the artifact's dx' at `path` from the Monte-Carlo part its provenance holds
    (after a change of ESTIMATE_MARGIN, LAG or DXP_FLOOR); with `expert_seeds`, the expert's
    envelope on the emulator (expert_envelope) is measured anew over those flights, else the
    stored one is kept; with `add`, the new flights widen the stored envelope instead of
    replacing it (the envelope of both sets of flights). The file is rewritten. Returns the new
    dx' (12,)."""
    from dataclasses import replace

    from protocol.artifacts import load_policy
    from rtmpc.commands.expert import resolve_reference

    art = load_policy(path)
    mm = art.provenance.get("monitor_margins")
    if not isinstance(mm, dict) or "monte_carlo" not in mm:
        raise ValueError(f"{path}: no provenance.monitor_margins.monte_carlo to start from")
    mc = np.asarray(mm["monte_carlo"], dtype=float)
    env = mm.get("expert_emulator")
    seeds = mm.get("expert_seeds")
    if expert_seeds:
        new = expert_envelope(resolve_reference(art.name), art, expert_seeds)
        if add and env is not None:
            env = np.maximum(np.asarray(env, dtype=float), new).tolist()
            seeds = [*(seeds or []), *expert_seeds]
        else:
            env = new.tolist()
            seeds = list(expert_seeds)
    dxp = monitor_half_widths(mc, art.xp_mpc, art.dt,
                              None if env is None else np.asarray(env, dtype=float))
    prov = {**art.provenance, "monitor_margins": monitor_margins(
        mc, art.xp_mpc, art.dt, None if env is None else np.asarray(env, dtype=float), seeds)}
    save_policy(Path(path), replace(art, dxp=dxp, provenance=prov))
    return dxp


def main(argv: list[str] | None = None) -> int:
    """`python -m rtmpc.export --refresh-monitor POLICY.npz... [--expert-seeds N]`"""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m rtmpc.export", description=main.__doc__)
    ap.add_argument("--refresh-monitor", nargs="+", type=Path, required=True, metavar="NPZ")
    ap.add_argument("--expert-seeds", type=int, default=0, metavar="N",
                    help="measure the expert's envelope on the emulator anew over N lockstep "
                         "flights (seeds S..S+N-1); 0 keeps the stored one")
    ap.add_argument("--expert-first-seed", type=int, default=0, metavar="S",
                    help="first seed of those flights (default 0; seeds apart from the "
                         "evaluation's keep the monitor's calibration out of its test)")
    ap.add_argument("--add", action="store_true",
                    help="the new flights widen the stored envelope (both sets of flights) "
                         "instead of replacing it")
    args = ap.parse_args(argv)
    if args.expert_seeds < 0 or args.expert_first_seed < 0:
        ap.error("--expert-seeds and --expert-first-seed must be >= 0")
    seeds = list(range(args.expert_first_seed, args.expert_first_seed + args.expert_seeds))
    for p in args.refresh_monitor:
        dxp = refresh_monitor(p, seeds or None, add=args.add)
        print(f"{p}: dx' = {np.array2string(dxp, precision=4)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
