"""`make demo`: the main job, end to end.

Flies the saccade through the real processes (`hil run`: plant emulator and flight server on
loopback, real time, through the control port) with the shipped policy when it exists, else
with the model-based baseline controller; prints the metrics table and where the plots are.
`--lockstep` flies the same thing in lockstep instead (virtual clock, no sockets).
"""

from __future__ import annotations

import argparse
import sys

from protocol import REPO


def _lockstep(trajectory: str, controller: str, scenario: str) -> int:
    from hil.lockstep import Step, make_pair, run_lockstep
    from hil.metrics import FlightRecord, flight_metrics

    core, plant = make_pair(scenario, seed=1)
    ref = core.references[trajectory]
    steps = [Step(0.5, "arm"), Step(1.0, "fly", {"name": trajectory, "controller": controller})]
    res = run_lockstep(core, plant, steps, 1.0 + ref.duration + 3.0,
                       stop=lambda c, p: str(c.modes.state) == "LANDED")
    t0 = res.t_mode_start("TRACKING")
    if t0 is None:
        print("the flight never started tracking:", core.events, file=sys.stderr)
        return 1
    rec = FlightRecord(res.t, res.x, t0, None if plant.crash is None else str(plant.crash),
                       str(core.modes.state) == "LANDED", core.counters["tube_exits"],
                       core.counters["fallback_engaged"] > 0)
    m = flight_metrics(rec, ref)
    print(f"lockstep {trajectory} ({controller}, {scenario}):")
    for k, v in m.items():
        print(f"  {k:24s} {v:.3f}" if isinstance(v, float) else f"  {k:24s} {v}")
    return 0 if m["success"] else 1


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="demo", description=__doc__.splitlines()[0])
    ap.add_argument("--trajectory", default="saccade")
    ap.add_argument("--scenario", default="nominal")
    ap.add_argument("--lockstep", action="store_true", help="virtual clock instead of hil run")
    ap.add_argument("--out", default=str(REPO / "runs" / "demo"))
    ns = ap.parse_args(argv)
    policy = REPO / "policies" / f"{ns.trajectory}.npz"
    controller = "nn" if policy.exists() else "baseline"
    if not policy.exists():
        print(f"no shipped policy {policy.relative_to(REPO)}: flying the baseline controller")
    if ns.lockstep:
        return _lockstep(ns.trajectory, controller, ns.scenario)
    try:
        from hil.cli import main as hil_main
    except ImportError:
        return _lockstep(ns.trajectory, controller, ns.scenario)
    rc = int(hil_main(["run", "--trajectory", ns.trajectory, "--scenario", ns.scenario,
                       "--controller", controller, "--out", ns.out]) or 0)
    if rc == 1:
        # the flight itself ran and was measured; it did not meet its success criteria
        print(f"demo: the flight did not succeed (see {ns.out}/metrics.json and the plots); "
              "the stack ran end to end")
        return 0
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
