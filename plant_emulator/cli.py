"""`plant-emulator --config configs/emulator.toml --scenario NAME [--summary PATH]
[--truth PATH] [--seed N] [--duration S]`: the simulated rig in real time on UDP."""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time
from pathlib import Path

import numpy as np

from plant_emulator.config import load_emulator_config
from plant_emulator.core import PlantCore
from plant_emulator.scenario import load_scenario
from plant_emulator.shell import EmulatorShell
from plant_emulator.truth import TruthWriter
from robot_model.actuators import load_actuators
from robot_model.configio import ConfigError
from robot_model.params import load_robot_params


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="plant-emulator", description=__doc__)
    ap.add_argument("--config", required=True, help="emulator config TOML (e.g. "
                    "configs/emulator.toml)")
    ap.add_argument("--scenario", default="nominal", help="scenario name or path")
    ap.add_argument("--summary", type=Path, help="write the JSON summary here at exit")
    ap.add_argument("--truth", type=Path, help="write the ground-truth MCAP log here")
    ap.add_argument("--seed", type=int, help="RNG seed (default: [emulator].seed)")
    ap.add_argument("--duration", type=float, help="stop after this many seconds")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        cfg = load_emulator_config(args.config)
        scenario = load_scenario(args.scenario, cfg.scenarios)
        robot = load_robot_params(cfg.robot)
        bank, dac = load_actuators(cfg.actuators)
    except ConfigError as exc:
        print(f"plant-emulator: {exc}", file=sys.stderr)
        return 2
    seed = cfg.shell.seed if args.seed is None else args.seed
    try:
        import uvloop

        uvloop.install()
    except ImportError:  # pragma: no cover - non-Linux fallback
        pass
    t0 = time.monotonic()
    core = PlantCore(robot, bank, dac, scenario, np.random.default_rng(seed), t0=t0)
    truth = None
    if args.truth is not None:
        truth = TruthWriter(args.truth, cfg.shell.truth_chunk_bytes,
                            {"scenario": scenario.name, "seed": str(seed),
                             "config": str(Path(args.config).resolve())})
    try:
        shell = EmulatorShell(core, cfg.shell, cfg.mocap, cfg.dac_command, cfg.dac_sync,
                              truth, args.summary,
                              {"seed": seed, "truth": None if args.truth is None
                               else str(args.truth)})
    except OSError as exc:
        print(f"plant-emulator: cannot bind {cfg.dac_command}: {exc}", file=sys.stderr)
        return 1
    print(f"plant-emulator: scenario {scenario.name}, seed {seed}; mocap -> "
          f"{cfg.mocap[0]}:{cfg.mocap[1]}, sync -> {cfg.dac_sync[0]}:{cfg.dac_sync[1]}, "
          f"commands on {cfg.dac_command[0]}:{cfg.dac_command[1]}", file=sys.stderr, flush=True)
    summary = asyncio.run(shell.run(args.duration))
    brief = {k: summary[k] for k in ("sim_time", "real_time_factor", "cpu_fraction", "crash")}
    print(f"plant-emulator: done {json.dumps(brief)}", file=sys.stderr)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
