"""`hil demo`: the main job, end to end (`make demo`).

Flies the saccade through the real processes (`hil run`: plant emulator and flight server on
loopback, real time, through the control port) with the shipped policy when it exists, else
with the model-based baseline controller; prints the metrics table and where the plots are.
`--lockstep` flies the same thing in lockstep instead (virtual clock, no sockets).
"""

from __future__ import annotations

import argparse
from typing import Any

from hil.commands import run as run_command
from hil.demo import demo_controller, lockstep_demo
from protocol import REPO


def register(subparsers: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "demo", help="the saccade end to end (make demo)",
        description=__doc__.splitlines()[0])
    p.add_argument("--trajectory", default="saccade")
    p.add_argument("--scenario", default="nominal")
    p.add_argument("--lockstep", action="store_true", help="virtual clock instead of hil run")
    p.add_argument("--out", default=str(REPO / "runs" / "demo"))
    p.set_defaults(func=run)
    return p


def run(ns: argparse.Namespace) -> int:
    controller = demo_controller(ns.trajectory)
    if controller == "baseline":
        policy = REPO / "policies" / f"{ns.trajectory}.npz"
        print(f"no shipped policy {policy.relative_to(REPO)}: flying the baseline controller")
    if ns.lockstep:
        return lockstep_demo(ns.trajectory, controller, ns.scenario)
    ap = argparse.ArgumentParser(prog="hil")
    run_command.register(ap.add_subparsers())
    flight = ap.parse_args(["run", "--trajectory", ns.trajectory, "--scenario", ns.scenario,
                            "--controller", controller, "--out", ns.out])
    rc = int(flight.func(flight))
    if rc == 1:
        # the flight itself ran and was measured; it did not meet its success criteria
        print(f"demo: the flight did not succeed (see {ns.out}/metrics.json and the plots); "
              "the stack ran end to end")
        return 0
    return rc
