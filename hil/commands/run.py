"""`hil run`: fly one experiment through the real processes (N repeats), metrics and plots.

    hil run --trajectory NAME --scenario NAME --controller nn|baseline [--rate HZ]
            [--policy PATH] [--hidden N] [--repeat N] [--out DIR] [--seed N] [--rig-seed N]
            [--dac-target auto|HOST:PORT] [--c-policy PATH [--c-policy-variant f32|q15]]
            [--core KEY=VALUE ...] [--actuators ACTUATORS.toml]
"""

from __future__ import annotations

import argparse
import datetime as _dt
import shlex
import sys
import tomllib
from pathlib import Path
from typing import Any

from flight_server.control import C_POLICY_VARIANTS
from hil.live import DEFAULT_RT_PRIORITY, FlightError
from hil.run import Experiment, format_table, run_experiment, stderr_progress
from protocol import REPO


def register(subparsers: Any) -> argparse.ArgumentParser:
    r: argparse.ArgumentParser = subparsers.add_parser(
        "run", help="fly one experiment (N repeats), metrics and plots")
    r.add_argument("--trajectory", required=True, help="library trajectory (references/)")
    r.add_argument("--scenario", default="nominal", help="configs/scenarios/NAME.toml")
    r.add_argument("--controller", choices=("nn", "baseline"), default="nn")
    r.add_argument("--rate", type=int, help="feedback rate (Hz): 1000, 500, 330, 200, ...")
    r.add_argument("--policy", type=Path, help="policy artifact (default policies/NAME.npz)")
    r.add_argument("--hidden", type=int, help="hidden size: policies/NAME_hN.npz")
    r.add_argument("--repeat", type=int, default=1, help="flights, each with its own seed")
    r.add_argument("--seed", type=int, default=1, help="emulator seed of the first flight")
    r.add_argument("--rig-seed", type=int, metavar="N",
                   help="fly member N of the scenario's rig family, repeat k member N + k "
                        "(default: the rig as written)")
    r.add_argument("--out", type=Path, help="run folder (default runs/hil/NAME-...)")
    r.add_argument("--rt-priority", type=int, default=DEFAULT_RT_PRIORITY,
                   help="SCHED_FIFO priority of server and emulator, each on its own core "
                        "(0: ordinary scheduling)")
    r.add_argument("--dac-target", metavar="auto|HOST:PORT",
                   help="fly through a DAC target firmware: the emulator's --dac-target "
                        "('auto': build firmware/dac_target and start it for each flight; "
                        "default: the emulator's own DAC)")
    r.add_argument("--c-policy", type=Path, metavar="PATH",
                   help="the server flies the exported C policy (rtmpc export-c; a "
                        "libpolicy.so, an export folder or a folder of NAME/ exports) "
                        "instead of the NumPy runtime")
    r.add_argument("--c-policy-variant", choices=C_POLICY_VARIANTS,
                   help="the C policy's variant (default f32)")
    r.add_argument("--core", action="append", default=[], metavar="KEY=VALUE",
                   help="a [core] key of the server's config for this run, a TOML value "
                        "(e.g. predict_ahead_ms=10.8 actuation_delay_ms=13.8, the settings "
                        "`rtmpc identify` prints for a slow rig); repeatable")
    r.add_argument("--actuators", type=Path, metavar="TOML",
                   help="the server's actuator calibration (its [paths] actuators), e.g. "
                        "one `hil balance` measured on the scenario's robot")
    r.set_defaults(func=run)
    return r


def core_keys(items: list[str]) -> tuple[tuple[str, Any], ...]:
    """--core KEY=VALUE items as (key, TOML value) pairs; ValueError for a malformed one."""
    out = []
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip() or not value.strip():
            raise ValueError(f"--core {item!r}: expected KEY=VALUE")
        try:
            out.append((key.strip(), tomllib.loads(f"v = {value.strip()}")["v"]))
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"--core {item!r}: {value.strip()!r} is not a TOML value "
                             f"({exc})") from exc
    return tuple(out)


def run(ns: argparse.Namespace) -> int:
    if ns.repeat < 1:
        print("hil run: --repeat must be >= 1", file=sys.stderr)
        return 2
    if ns.controller == "baseline" and (ns.policy or ns.hidden):
        print("hil run: --policy / --hidden need --controller nn", file=sys.stderr)
        return 2
    if ns.c_policy_variant and not ns.c_policy:
        print("hil run: --c-policy-variant needs --c-policy", file=sys.stderr)
        return 2
    try:
        core = core_keys(ns.core)
    except ValueError as exc:
        print(f"hil run: {exc}", file=sys.stderr)
        return 2
    c_policy = ns.c_policy.resolve() if ns.c_policy else None
    exp = Experiment(ns.trajectory, ns.scenario, ns.controller, ns.rate, ns.policy, ns.hidden,
                     ns.repeat, ns.seed, ns.rt_priority, ns.rig_seed, ns.dac_target,
                     c_policy, ns.c_policy_variant, core,
                     ns.actuators.resolve() if ns.actuators else None)
    out = ns.out
    if out is None:
        stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        out = REPO / "runs" / "hil" / f"{ns.trajectory}-{ns.scenario}-{ns.controller}-{stamp}"
    command = shlex.join(["hil", "run", "--trajectory", ns.trajectory, "--scenario",
                          ns.scenario, "--controller", ns.controller, "--repeat",
                          str(ns.repeat), "--seed", str(ns.seed)]
                         + (["--rig-seed", str(ns.rig_seed)] if ns.rig_seed is not None else [])
                         + (["--rate", str(ns.rate)] if ns.rate else [])
                         + (["--policy", str(ns.policy)] if ns.policy else [])
                         + (["--hidden", str(ns.hidden)] if ns.hidden else [])
                         + (["--dac-target", ns.dac_target] if ns.dac_target else [])
                         + (["--c-policy", str(ns.c_policy)] if ns.c_policy else [])
                         + (["--c-policy-variant", ns.c_policy_variant]
                            if ns.c_policy_variant else [])
                         + [a for item in ns.core for a in ("--core", item)]
                         + (["--actuators", str(ns.actuators)] if ns.actuators else []))
    try:
        metrics = run_experiment(exp, out, stderr_progress, command)
    except (FileNotFoundError, FlightError) as exc:
        print(f"hil run: {exc}", file=sys.stderr)
        return 2
    print(format_table(metrics))
    print(f"metrics: {Path(out) / 'metrics.json'}")
    for name in ("flight.png", "path.png"):
        if (Path(out) / name).exists():
            print(f"plot: {Path(out) / name}")
    return 0 if metrics["success"] else 1
