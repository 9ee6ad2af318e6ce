"""The in-flight thrust gain on training rigs: what its two parts each buy.

The server learns the robot's thrust gain eta from the UKF's external force and divides the
policy's thrust by it; the force it explains, (eta - 1) F b3, is taken out of the force the
compensation tilts the policy's gravity by (flight_server.control.thrust_gain). Variants,
each flying the shipped policies in lockstep with the tube monitor off (the whole maneuver
flies) on training rigs 0..N-1 of the scenario's family (hil.seeds, the seeds bench/
tube_budget.py flies):
- off: no thrust gain (`[feedback] thrust_gain_tau_s = 0`);
- divide only: the thrust divided by eta, the compensation shown the whole force;
- residual only: the compensation shown the force less (eta - 1) F b3, the thrust not divided;
- shipped: both.

    .venv/bin/python bench/thrust_gain_ablation.py [--rigs 8] [--workers 2]
        [--out docs/results/thrust_gain.md]

Prints and writes one row per experiment and variant: completed flights, mean RMS position,
lateral and altitude (cm) over the rigs, and the learnt eta's range at the end of tracking.
Training rigs only: this is where the setting was chosen, never where it is reported (the
held-out table is `rtmpc heldout`).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from flight_server.control import ThrustGain  # noqa: E402
from flight_server.core import build_core  # noqa: E402
from hil import DEFAULT_CONFIG  # noqa: E402
from hil.evaluate import fly  # noqa: E402
from hil.seeds import TRAINING_RIGS, check_training  # noqa: E402
from protocol import load_policy, load_reference  # noqa: E402

SEED = 400
"""First emulator seed (bench/tube_budget.py's: training seeds)."""
EXPERIMENTS = (("figure8", "figure8", "nominal"), ("circle", "circle", "nominal"),
               ("saccade", "saccade", "nominal"), ("flips_10", "flips_10", "nominal"),
               ("wind_160", "repeated_saccade", "wind_160"),
               ("mapping_error_33", "repeated_saccade", "mapping_error_33"))
VARIANTS = ("off", "divide only", "residual only", "shipped")


class _DivideOnly(ThrustGain):
    """eta divides the thrust; the compensation sees the whole force."""

    def residual(self, f_ext: np.ndarray, q: np.ndarray, f_applied: float) -> np.ndarray:
        self._resid[:] = f_ext
        return self._resid


class _ResidualOnly(ThrustGain):
    """eta is taken out of the compensated force; the thrust is not divided (eta reads 1)."""

    learnt = 1.0

    def update(self, f_ext: np.ndarray, q: np.ndarray, f_applied: float,
               height: float) -> None:
        self.eta = self.learnt
        super().update(f_ext, q, f_applied, height)
        self.learnt, self.eta = self.eta, 1.0

    def reset(self) -> None:
        super().reset()
        self.learnt = 1.0

    def residual(self, f_ext: np.ndarray, q: np.ndarray, f_applied: float) -> np.ndarray:
        self.eta = self.learnt
        try:
            return super().residual(f_ext, q, f_applied)
        finally:
            self.eta = 1.0


def flight(exp: tuple[str, str, str], variant: str, rig: int, seed: int) -> dict[str, Any]:
    """One tube-off lockstep flight: its metrics and the eta learnt by its end."""
    _, traj, scenario = exp
    core = build_core(DEFAULT_CONFIG)
    tau = core.ctrl_cfg.thrust_gain_tau_s or 1.0
    cls = {"off": None, "divide only": _DivideOnly, "residual only": _ResidualOnly,
           "shipped": ThrustGain}[variant]
    core.thrust_gain = None if cls is None else cls(tau, core.cfg.tick_period,
                                                    core.robot.weight)
    etas: list[float] = []
    orig = core._control

    def control(est: Any, now: float, dt: float, est_now: Any) -> Any:
        out = orig(est, now, dt, est_now)
        g = core.thrust_gain
        if g is not None and core.modes.mode.name == "TRACKING":
            etas.append(g.learnt if isinstance(g, _ResidualOnly) else g.eta)
        return out

    core._control = control  # type: ignore[method-assign]
    ref = load_reference(REPO / "references" / f"{traj}.npz")
    pol = load_policy(REPO / "policies" / f"{traj}.npz")
    m = fly(ref, policy=pol, scenario=scenario, seed=seed, rig_seed=rig, tube=False,
            core=core).metrics
    return {"ok": bool(m["success"]), "rms": float(m["rms_position_cm"]),
            "lat": float(m["rms_lateral_cm"]), "alt": float(m["rms_altitude_cm"]),
            "eta": etas[-1] if etas else None}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rigs", type=int, default=8)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=REPO / "docs" / "results" / "thrust_gain.md")
    a = ap.parse_args()
    if a.rigs < 1:
        ap.error("--rigs must be at least 1")
    rigs = list(TRAINING_RIGS[:a.rigs])
    seeds = [SEED + k for k in range(a.rigs)]
    check_training(rigs, seeds)
    t0 = time.monotonic()
    keys = [(e, v, r, s) for e in EXPERIMENTS for v in VARIANTS
            for r, s in zip(rigs, seeds, strict=True)]
    with ProcessPoolExecutor(a.workers) as ex:
        futs = [ex.submit(flight, *k) for k in keys]
        res = [f.result() for f in tqdm(futs, unit="flight")]
    lines = [f"Training rigs 0-{a.rigs - 1} (emulator seeds {SEED}-{SEED + a.rigs - 1}), "
             "lockstep, the shipped policies, tube monitor off; means over the rigs "
             "(`.venv/bin/python bench/thrust_gain_ablation.py"
             + (f" --rigs {a.rigs}" if a.rigs != 8 else "") + "`).", "",
             "| experiment | variant | completed | RMS position (cm) | lateral (cm) "
             "| altitude (cm) | eta at the end, min-max |", "|---|---|---|---|---|---|---|"]
    n = a.rigs
    for i, exp in enumerate(EXPERIMENTS):
        for j, v in enumerate(VARIANTS):
            rows = res[(i * len(VARIANTS) + j) * n:(i * len(VARIANTS) + j + 1) * n]
            etas = [r["eta"] for r in rows if r["eta"] is not None]
            span = f"{min(etas):.3f}-{max(etas):.3f}" if etas else "-"
            lines.append(
                f"| {exp[0]} | {v} | {sum(r['ok'] for r in rows)}/{n} | "
                f"{statistics.fmean(r['rms'] for r in rows):.3f} | "
                f"{statistics.fmean(r['lat'] for r in rows):.3f} | "
                f"{statistics.fmean(r['alt'] for r in rows):.3f} | {span} |")
    md = "# The in-flight thrust gain: what each part buys\n\n" + "\n".join(lines) + "\n"
    print(md)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(md)
    print(f"wrote {a.out} ({time.monotonic() - t0:.0f} s)")


if __name__ == "__main__":
    main()
