"""`hil balance --scenario NAME --out ACTUATORS.toml [--rig-seed N] [--plot PNG]`: calibrate
the server's f2v maps on the emulated robot's force balance.

What a lab does on its bench before flying a new robot: each module's cycle-mean lift against
the commanded amplitude, the body held at rest (plant_emulator.balance), written as the
server's actuator calibration (configs/actuators.toml's layout, one table per module). Point
the server config's `[paths] actuators` at the file, or fly it with `hil run --actuators`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from plant_emulator import load_scenario
from plant_emulator.balance import DEFAULT_VOLTS, balance_lifts, calibration_toml
from protocol import CONFIG_DIR, ConfigError
from robot_model import load_actuators


def register(subparsers: Any) -> argparse.ArgumentParser:
    r: argparse.ArgumentParser = subparsers.add_parser(
        "balance", help="calibrate the f2v maps on the emulated robot's force balance",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    r.add_argument("--scenario", required=True, help="configs/scenarios/NAME.toml or a path")
    r.add_argument("--rig-seed", type=int, metavar="N",
                   help="member N of the scenario's rig family (default: the rig as written)")
    r.add_argument("--out", type=Path, required=True, help="actuators TOML to write")
    r.add_argument("--actuators-config", type=Path, default=CONFIG_DIR / "actuators.toml",
                   help="the calibration it replaces (its DAC and v_max are kept)")
    r.add_argument("--plot", type=Path, help="draw the measured lifts beside the old maps")
    r.set_defaults(func=run)
    return r


def run(ns: argparse.Namespace) -> int:
    try:
        sc = load_scenario(ns.scenario, rig_seed=ns.rig_seed)
        bank, dac = load_actuators(ns.actuators_config)
    except (ConfigError, OSError) as exc:
        print(f"hil balance: {exc}", file=sys.stderr)
        return 2
    volts = list(DEFAULT_VOLTS)
    lifts = balance_lifts(sc, bank, dac, volts)
    what = f"scenario {sc.name}" + ("" if ns.rig_seed is None else f", rig {ns.rig_seed}")
    ns.out.parent.mkdir(parents=True, exist_ok=True)
    ns.out.write_text(calibration_toml(volts, lifts, bank, dac, what))
    old = np.array([bank.forces(np.full(4, v)) for v in volts])
    print(f"{'V':>6}  " + "  ".join(f"module {i + 1} mN (was)" for i in range(4)))
    for v, row, was in zip(volts, lifts, old, strict=True):
        print(f"{v:6.0f}  " + "  ".join(f"{1e3 * a:8.3f} ({1e3 * b:6.3f})"
                                         for a, b in zip(row, was, strict=True)))
    print(f"calibration: {ns.out}")
    if ns.plot is not None:
        _plot(ns.plot, volts, lifts, old, what)
        print(f"plot: {ns.plot}")
    return 0


def _plot(path: Path, volts: list[float], lifts: np.ndarray, old: np.ndarray,
          what: str) -> None:
    import matplotlib  # matplotlib: loaded only when a plot is drawn
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # matplotlib: likewise

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for i in range(4):
        line, = ax.plot(volts, 1e3 * lifts[:, i], "o-", ms=3, label=f"module {i + 1}, balance")
        ax.plot(volts, 1e3 * old[:, i], "--", color=line.get_color(), lw=1,
                label=f"module {i + 1}, configured map")
    ax.set_xlabel("commanded amplitude (V)")
    ax.set_ylabel("cycle-mean lift (mN)")
    ax.set_title(f"Force balance: {what}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
