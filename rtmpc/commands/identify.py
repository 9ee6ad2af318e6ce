"""`rtmpc identify LOG [LOG...] --out RIG.toml`: the rig's parameters from its flight logs.

Reads only the server flight logs (their /mocap and /dac channels, docs/protocol.md) and the
lab's own configuration (robot, actuator calibration, the estimator's Vicon latency, the
library reference flown). Writes RIG.toml (a scenario extending nominal) and RIG.json (the
95 % interval of every parameter), and prints the fit and its residuals, and the server's
[core] delay keys when the rig's actuator delay is beyond nominal's. A fit whose intervals
say the flights did not identify the rig (rtmpc.identify.report.CI_LIMITS) is not written
(exit status 3) unless --accept-wide.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from protocol import CONFIG_DIR, REPO, ConfigError, load_reference, load_toml
from robot_model import (
    DEFAULT_ACTUATORS_TOML,
    DEFAULT_ROBOT_TOML,
    load_actuators,
    load_robot_params,
)
from rtmpc.identify import (
    IdentifyError,
    fit,
    load_flight,
    server_core,
    table,
    untrusted,
    write,
)


def register(subparsers: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "identify", help="identify a rig from its flight logs (sysid flights)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("logs", nargs="+", type=Path, metavar="LOG", help="server flight log (MCAP)")
    p.add_argument("--out", type=Path, required=True, help="scenario TOML to write (RIG.toml)")
    p.add_argument("--mass", type=float, help="weighed mass of the robot (kg); default the "
                                              "configured mass")
    p.add_argument("--robot-config", type=Path, default=DEFAULT_ROBOT_TOML)
    p.add_argument("--actuators-config", type=Path, default=DEFAULT_ACTUATORS_TOML)
    p.add_argument("--estimator-config", type=Path, default=CONFIG_DIR / "estimator.toml",
                   help="its [ukf] latency_s is the lab's measured Vicon latency")
    p.add_argument("--references", type=Path, default=REPO / "references",
                   help="directory of the library references flown")
    p.add_argument("--accept-wide", action="store_true",
                   help="write the rig even when its intervals say the flights did not "
                        "identify it (rtmpc.identify.report.CI_LIMITS)")
    p.set_defaults(func=run)
    return p


def run(ns: argparse.Namespace) -> int:
    try:
        robot = load_robot_params(ns.robot_config)
        bank, _ = load_actuators(ns.actuators_config)
        latency = float(load_toml(ns.estimator_config)["ukf"]["latency_s"])
        flights = [load_flight(p) for p in ns.logs]
    except (ConfigError, IdentifyError, KeyError, OSError) as exc:
        print(f"rtmpc identify: {exc}", file=sys.stderr)
        return 2
    refs = {}
    for fd in flights:
        path = ns.references / f"{fd.trajectory}.npz"
        if fd.trajectory and fd.trajectory not in refs and path.is_file():
            refs[fd.trajectory] = load_reference(path)
    mass_scale = 1.0 if ns.mass is None else ns.mass / robot.mass
    try:
        result = fit(flights, robot, bank, refs, mass_scale=mass_scale)
    except ValueError as exc:
        print(f"rtmpc identify: {exc}", file=sys.stderr)
        return 2
    logs = [str(p) for p in ns.logs]
    print(table(result))
    wide = untrusted(result)
    if wide and not ns.accept_wide:
        print("rtmpc identify: these flights do not identify the rig: " + "; ".join(wide)
              + ". Fly sysid again (docs/bringup.md, step 1: bring-up gains for a slow loop), "
              f"or --accept-wide to write it anyway. {ns.out} not written.", file=sys.stderr)
        return 3
    toml_path, json_path = write(result, robot, latency, ns.out, logs)
    core = server_core(result, robot, latency)
    if core:
        print("the actuator delay is beyond nominal's: set in the server config's [core] "
              "(docs/bringup.md, step 4)\n" + "\n".join(f"  {k} = {v:g}" for k, v in core.items()))
    print(f"scenario: {toml_path}\nintervals: {json_path}")
    return 0
