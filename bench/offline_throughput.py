"""Throughput of the offline pipeline's parallel work with 1 and 2 workers.

- Monte-Carlo tube rollouts (rtmpc.expert.build_tube): the expert's closed loop on the model
  plant under random-walk disturbances, one rollout per task, for the first `--duration` s of
  the saccade; through a process pool and a dask LocalCluster of 1 and 2 workers.
- Policy rollouts (what DAgger and the policy selection fly): lockstep flights of the shipped
  saccade policy against the emulator core, one flight per task, on the same executors.

Each configuration runs `--repeat` times; the figures are the median rate per minute and the
ratio 2 workers / 1 worker (the pool's start-up is inside the timing: it is part of what a
run pays). The nominal closed loop of the tube is solved once beforehand and shared, so the
rollouts alone are timed.

    .venv/bin/python bench/offline_throughput.py [--duration S] [--rollouts N] [--flights N]
                                                 [--repeat N] [--json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from dataclasses import replace
from typing import Any

from hil.evaluate import fly
from hil.run import load_library_reference
from protocol import REPO, load_policy
from robot_model import load_robot_params
from rtmpc.expert import build_tube, load_nmpc_config, load_tube_config
from rtmpc.problem import default_sets
from rtmpc.workspace import get_executor

EXECUTORS = ("process:1", "process:2", "dask:1", "dask:2")


def _flight(seed: int) -> float:
    """One lockstep saccade of the shipped policy (a task: top level, picklable)."""
    ref = load_library_reference("saccade")
    f = fly(ref, policy=load_policy(REPO / "policies" / "saccade.npz"), seed=seed)
    return float(f.metrics["rms_position_cm"] or 0.0)


def tube_rate(spec: str, duration: float, rollouts: int, nominal: Any) -> float:
    """Tube rollouts per minute on executor `spec` (start-up included)."""
    params = load_robot_params()
    ref = load_library_reference("saccade")
    t0 = time.perf_counter()
    with get_executor(spec) as ex:
        build_tube(load_nmpc_config(), replace(load_tube_config(), seed=1), params, ref, ex,
                   sets=default_sets(params), duration=duration, rollouts=rollouts,
                   nominal=nominal)
    return 60.0 * rollouts / (time.perf_counter() - t0)


def flight_rate(spec: str, flights: int) -> float:
    """Lockstep policy flights per minute on executor `spec` (start-up included)."""
    t0 = time.perf_counter()
    with get_executor(spec) as ex:
        list(ex.map(_flight, range(flights)))
    return 60.0 * flights / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=1.0, help="s of the saccade per rollout")
    ap.add_argument("--rollouts", type=int, default=8, help="tube rollouts per run")
    ap.add_argument("--flights", type=int, default=4, help="policy flights per run")
    ap.add_argument("--repeat", type=int, default=3, help="runs per configuration")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = ap.parse_args()
    params = load_robot_params()
    ref = load_library_reference("saccade")
    nominal = build_tube(load_nmpc_config(), replace(load_tube_config(), seed=1), params, ref,
                         get_executor("serial"), sets=default_sets(params),
                         duration=args.duration, rollouts=1).nominal
    out: dict[str, dict[str, float]] = {}
    for spec in EXECUTORS:
        tubes = [tube_rate(spec, args.duration, args.rollouts, nominal)
                 for _ in range(args.repeat)]
        flights = [flight_rate(spec, args.flights) for _ in range(args.repeat)]
        out[spec] = {"tube_rollouts_per_min": statistics.median(tubes),
                     "policy_flights_per_min": statistics.median(flights)}
        print(f"{spec:10s} tube rollouts/min {out[spec]['tube_rollouts_per_min']:7.1f}   "
              f"policy flights/min {out[spec]['policy_flights_per_min']:7.1f}", flush=True)
    for kind in ("process", "dask"):
        one, two = out[f"{kind}:1"], out[f"{kind}:2"]
        print(f"{kind}: 2 workers / 1 worker: tube "
              f"{two['tube_rollouts_per_min'] / one['tube_rollouts_per_min']:.2f}x, flights "
              f"{two['policy_flights_per_min'] / one['policy_flights_per_min']:.2f}x")
    if args.json:
        print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
