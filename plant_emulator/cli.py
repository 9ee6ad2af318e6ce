"""`plant-emulator --config configs/emulator.toml --scenario NAME [--summary PATH]
[--truth PATH] [--seed N] [--rig-seed N] [--duration S] [--start-position X Y Z]
[--start-state TRUTH.mcap] [--control HOST:PORT] [--dac-target auto|HOST:PORT]`: the
simulated rig in real time on UDP."""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from plant_emulator.actuation.target import TargetClock, TargetDac
from plant_emulator.config import load_emulator_config, parse_endpoint
from plant_emulator.core import PlantCore
from plant_emulator.scenario import Scenario, load_scenario
from plant_emulator.shell import DacTargetProcess, EmulatorShell, build_dac_target
from plant_emulator.truth import TruthWriter, read_truth
from protocol import REPO, ConfigError
from robot_model import DacParams, load_actuators, load_robot_params, make_state

"""Environment variable giving --dac-target's default (`hil run --dac-target` sets it)."""
DAC_TARGET_SRC = REPO / "firmware" / "dac_target"
KEY_ENV = "DAC_LINK_KEY_HEX"
"""The environment variable that hands a started DAC target its link key (hex)."""


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="plant-emulator", description=__doc__)
    ap.add_argument("--config", required=True, help="emulator config TOML (e.g. "
                    "configs/emulator.toml)")
    ap.add_argument("--scenario", default="nominal", help="scenario name or path")
    ap.add_argument("--summary", type=Path, help="write the JSON summary here at exit")
    ap.add_argument("--truth", type=Path, help="write the ground-truth MCAP log here")
    ap.add_argument("--seed", type=int, help="RNG seed (default: [emulator].seed)")
    ap.add_argument("--rig-seed", type=int, metavar="N",
                    help="fly member N of the scenario's rig family (its [rig] table); "
                         "default: the rig as written")
    ap.add_argument("--duration", type=float, help="stop after this many seconds")
    ap.add_argument("--start-position", type=float, nargs=3, metavar=("X", "Y", "Z"),
                    help="initial position (m, world); Z = 0 rests on the floor")
    ap.add_argument("--start-state", type=Path, metavar="TRUTH",
                    help="resume the robot from the last sample of this truth log (a "
                    "restarted emulator); the DAC cycle counter starts again from its epoch")
    ap.add_argument("--control", metavar="HOST:PORT",
                    help="UDP fault-control socket (JSON: fire / inject / restart)")
    ap.add_argument("--dac-target", metavar="auto|HOST:PORT",
                    default=None,
                    help="drive the actuators from a DAC target firmware instead of the "
                         "emulator's own DAC model: 'auto' builds firmware/dac_target and "
                         "starts it on the config's dac_command and dac_sync addresses; "
                         "HOST:PORT receives the amplitude reports of a target started "
                         "elsewhere; 'none' the emulator's own DAC (default)")
    return ap


def _ipv4(addr: tuple[str, int]) -> str:
    """HOST:PORT with the host as an IPv4 address (the target's parser takes no names)."""
    return f"{socket.gethostbyname(addr[0])}:{addr[1]}"


def start_dac_target(exe: Path, command: tuple[str, int], sync: tuple[str, int],
                     reports: tuple[str, int], epoch: float, dac: DacParams,
                     scenario: Scenario, key: bytes | None = None) -> DacTargetProcess:
    """Start the POSIX DAC target: commands on `command`, syncs to `sync`, amplitude reports
    to `reports`, DAC time = CLOCK_MONOTONIC - epoch (s); the period and voltage limit of the
    actuator config, the watchdog and the lead of the scenario's [dac]; `key`: the DAC link's
    key (an authenticated link; handed over in the child's environment, not its argv)."""
    sc = scenario.dac
    auth: list[str] = []
    env = None
    if key is not None:
        auth = ["--key-env", KEY_ENV]
        env = {**os.environ, KEY_ENV: key.hex()}
    return DacTargetProcess([
        str(exe), "--listen", _ipv4(command), "--sync", _ipv4(sync), "--amplitudes",
        _ipv4(reports), "--epoch", repr(epoch), "--period", repr(dac.period), "--v-limit",
        repr(dac.v_limit), "--watchdog-timeout", repr(sc.watchdog_timeout),
        "--watchdog-ramp", repr(sc.watchdog_ramp), "--max-lead", str(sc.max_lead_cycles),
        "--exit-with-parent", *auth], env=env)


def start_state(args: argparse.Namespace) -> np.ndarray | None:
    """The initial state (13,) from --start-state and/or --start-position, None if neither."""
    x: np.ndarray | None = None
    if args.start_state is not None:
        tr = read_truth(args.start_state)
        if tr["t"].size == 0:
            raise ConfigError(f"--start-state {args.start_state}: no truth samples")
        x = np.concatenate([tr["p"][-1], tr["v"][-1], tr["q"][-1], tr["omega"][-1]])
    if args.start_position is not None:
        if x is None:
            x = make_state()
        x[0:3] = args.start_position
    return x


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        cfg = load_emulator_config(args.config)
        scenario = load_scenario(args.scenario, cfg.scenarios, rig_seed=args.rig_seed)
        robot = load_robot_params(cfg.robot)
        bank, dac = load_actuators(cfg.actuators)
        x0 = start_state(args)
        control = None if args.control is None else parse_endpoint(args.control, "--control")
        target = (None if args.dac_target in (None, "", "none") else args.dac_target)
        reports = (None if target is None else ("127.0.0.1", 0) if target == "auto"
                   else parse_endpoint(target, "--dac-target"))
        exe = build_dac_target(DAC_TARGET_SRC) if target == "auto" else None
    except (ConfigError, OSError, subprocess.SubprocessError) as exc:
        print(f"plant-emulator: {exc}", file=sys.stderr)
        return 2
    seed = cfg.shell.seed if args.seed is None else args.seed
    try:
        import uvloop  # optional: not on every platform (pyproject.toml)

        uvloop.install()
    except ImportError:  # pragma: no cover - non-Linux fallback
        pass
    t0 = time.monotonic()
    tdac = None if reports is None else TargetDac(
        dac.period, dac.v_limit, TargetClock(t0 if target == "auto" else None),
        scenario.dac.watchdog_timeout, scenario.dac.watchdog_ramp, scenario.dac.max_lead_cycles)
    core = PlantCore(robot, bank, dac, scenario, np.random.default_rng(seed), x0=x0, t0=t0,
                     dac_target=tdac, dac_key=None if tdac is not None else cfg.dac_key)
    truth = None
    if args.truth is not None:
        truth = TruthWriter(args.truth, cfg.shell.truth_chunk_bytes,
                            {"scenario": scenario.name, "seed": str(seed),
                             "rig_seed": str(args.rig_seed),
                             "config": str(Path(args.config).resolve())})
    try:
        shell = EmulatorShell(core, cfg.shell, cfg.mocap, cfg.dac_command, cfg.dac_sync,
                              truth, args.summary,
                              {"seed": seed, "truth": None if args.truth is None
                               else str(args.truth),
                               "rig": None if scenario.rig is None else scenario.rig.as_dict()},
                              control, reports)
    except OSError as exc:
        print(f"plant-emulator: cannot bind {reports or cfg.dac_command}: {exc}",
              file=sys.stderr)
        return 1
    rig = "" if args.rig_seed is None else f", rig seed {args.rig_seed}"
    where = (f"commands on {cfg.dac_command[0]}:{cfg.dac_command[1]}" if reports is None else
             f"DAC target {target}: reports on {':'.join(map(str, shell.reports_address))}")
    if exe is not None:
        try:
            shell.target = start_dac_target(exe, cfg.dac_command, cfg.dac_sync,
                                            shell.reports_address, t0, dac, scenario,
                                            cfg.dac_key)
        except OSError as exc:
            print(f"plant-emulator: cannot start the DAC target {exe}: {exc}", file=sys.stderr)
            shell.close()
            return 1
        where += (f", pid {shell.target.pid}, commands on {cfg.dac_command[0]}:"
                  f"{cfg.dac_command[1]}")
    print(f"plant-emulator: scenario {scenario.name}{rig}, seed {seed}; mocap -> "
          f"{cfg.mocap[0]}:{cfg.mocap[1]}, sync -> {cfg.dac_sync[0]}:{cfg.dac_sync[1]}, "
          f"{where}", file=sys.stderr, flush=True)
    summary = asyncio.run(shell.run(args.duration))
    brief = {k: summary[k] for k in ("sim_time", "real_time_factor", "cpu_fraction", "crash")}
    print(f"plant-emulator: done {json.dumps(brief)}", file=sys.stderr)
    if shell.error is not None:
        print(f"plant-emulator: {shell.error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
