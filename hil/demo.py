"""The demo flight of `make demo` (`hil demo`): the saccade, end to end.

The shipped policy flies when it exists, else the model-based baseline controller.
`hil demo` flies it through the real processes (`hil run`). lockstep_demo flies the same thing
in lockstep instead (virtual clock, no sockets).
"""

from __future__ import annotations

import sys

from hil.lockstep import Step, make_pair, run_lockstep
from hil.metrics import FlightRecord, flight_metrics
from protocol import REPO


def demo_controller(trajectory: str) -> str:
    """"nn" when the shipped policy policies/TRAJECTORY.npz exists, else "baseline"."""
    return "nn" if (REPO / "policies" / f"{trajectory}.npz").exists() else "baseline"


def lockstep_demo(trajectory: str, controller: str, scenario: str) -> int:
    """Fly `trajectory` in lockstep (emulator seed 1) and print its flight metrics. Returns 0
    when the flight succeeded, else 1."""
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
