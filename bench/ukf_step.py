"""Benchmark of the flight server's UKF: cost of one prediction, one update, one 1 kHz tick
(`step`, with and without a pose due) and of `estimate` (forward propagation to now).

A hovering robot with ~400 Hz poses (jittered, noisy) is fed through the public API in
virtual time; every call is timed with perf_counter_ns. Prints medians and percentiles in
microseconds; `--json` prints one JSON object instead.

    .venv/bin/python bench/ukf_step.py [--ticks 20000] [--json]
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import time

import numpy as np

from flight_server.estimator import Ukf, UpdateResult, load_ukf_config
from robot_model import load_robot_params, quat_exp, quat_mul


def _pct(samples: list[float]) -> dict[str, float]:
    a = np.asarray(samples) * 1e-3  # ns -> us
    return {"p50": float(np.percentile(a, 50)), "p90": float(np.percentile(a, 90)),
            "p99": float(np.percentile(a, 99)), "max": float(a.max()), "n": int(a.size)}


def run(ticks: int, seed: int) -> dict[str, object]:
    rng = np.random.default_rng(seed)
    robot = load_robot_params()
    cfg = load_ukf_config()
    f = Ukf(cfg, robot)
    u = np.array([robot.weight, 0.0, 0.0])
    p0 = np.array([0.0, 0.0, 0.1])
    q0 = np.array([1.0, 0.0, 0.0, 0.0])
    predict: list[float] = []
    update: list[float] = []
    step_meas: list[float] = []
    step_plain: list[float] = []
    estimate: list[float] = []
    add: list[float] = []
    orig_predict, orig_update = f.predict, f.update

    def timed_predict(dt: float, u_: np.ndarray) -> None:
        t0 = time.perf_counter_ns()
        orig_predict(dt, u_)
        predict.append(time.perf_counter_ns() - t0)

    def timed_update(p: np.ndarray, q: np.ndarray, gate: bool = True) -> UpdateResult:
        t0 = time.perf_counter_ns()
        r = orig_update(p, q, gate)
        update.append(time.perf_counter_ns() - t0)
        return r

    setattr(f, "predict", timed_predict)  # noqa: B010 (instrument the instance)
    setattr(f, "update", timed_update)  # noqa: B010
    next_meas = 0.0
    gc.collect()
    gc.freeze()
    for k in range(ticks):
        now = k * 1e-3
        while next_meas <= now:
            pm = p0 + rng.normal(size=3) * 2e-4
            qm = quat_mul(q0, quat_exp(rng.normal(size=3) * math.radians(0.3)))
            t0 = time.perf_counter_ns()
            f.add_measurement(pm, qm, next_meas)
            add.append(time.perf_counter_ns() - t0)
            next_meas += rng.uniform(0.8, 1.2) / 400.0
        t0 = time.perf_counter_ns()
        f.estimate(now)
        t1 = time.perf_counter_ns()
        n_upd = len(update)
        f.step(u, now)
        t2 = time.perf_counter_ns()
        if k > 50:
            estimate.append(t1 - t0)
            (step_meas if len(update) > n_upd else step_plain).append(t2 - t1)
    gc.unfreeze()
    tick = [a + b for a, b in zip(estimate, step_meas + step_plain, strict=False)]
    return {
        "ticks": ticks,
        "predict_us": _pct(predict[50:]),
        "update_us": _pct(update[20:]),
        "step_with_update_us": _pct(step_meas),
        "step_without_update_us": _pct(step_plain),
        "estimate_us": _pct(estimate),
        "add_measurement_us": _pct(add[20:]),
        "predict_us_p50": float(np.percentile(np.asarray(predict[50:]) * 1e-3, 50)),
        "predict_us_p99": float(np.percentile(np.asarray(predict[50:]) * 1e-3, 99)),
        "update_us_p50": float(np.percentile(np.asarray(update[20:]) * 1e-3, 50)),
        "update_us_p99": float(np.percentile(np.asarray(update[20:]) * 1e-3, 99)),
        "ukf_tick_us_p50_approx": float(np.percentile(np.asarray(tick) * 1e-3, 50)),
        "counters": dict(f.counters),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=20000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args()
    res = run(args.ticks, args.seed)
    if args.json:
        print(json.dumps(res))
        return
    print(f"UKF, 15-dim error state, 31 sigma points, {args.ticks} ticks of 1 ms")
    for key in ("predict_us", "update_us", "step_with_update_us", "step_without_update_us",
                "estimate_us", "add_measurement_us"):
        s = res[key]
        assert isinstance(s, dict)
        print(f"  {key[:-3]:24s} p50 {s['p50']:7.1f}  p90 {s['p90']:7.1f}  p99 {s['p99']:7.1f}"
              f"  max {s['max']:8.1f} us  (n={s['n']})")
    print(f"  counters: {res['counters']}")


if __name__ == "__main__":
    main()
