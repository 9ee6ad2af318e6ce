"""Fault cases shared by the lockstep and the loopback fault flights (a saccade with the
fault 2.1 s after `fly`, inside its maneuver segment 2.07-2.54 s; the flip's impulse)."""

from __future__ import annotations

from typing import Any

import numpy as np

T_FAULT = 2.1  # s after `fly`: inside the saccade's maneuver segment

BENIGN: dict[str, list[dict[str, Any]]] = {
    "outage_50ms": [{"kind": "mocap_outage", "at": T_FAULT, "duration": 0.05}],
    "loss_bursts": [{"kind": "mocap_loss", "at": T_FAULT - 0.6 + 0.5 * i, "duration": 0.2,
                     "probability": 0.6} for i in range(3)],
    "delay_spike_20ms": [{"kind": "mocap_delay", "at": T_FAULT, "duration": 0.02,
                          "delay": 0.02}],
    "storm": [{"kind": "mocap_duplicate", "at": T_FAULT - 0.5, "duration": 1.0,
               "probability": 1.0, "count": 2, "delay": 0.0002},
              {"kind": "mocap_reorder", "at": T_FAULT - 0.5, "duration": 1.0,
               "probability": 0.3, "delay": 0.004},
              {"kind": "second_body", "at": T_FAULT - 0.5, "duration": 1.0,
               "body_name": "robot_spare", "body_position": [0.3, -0.3, 0.0]}],
}
"""Short mocap faults the UKF must coast through (docs/operations.md)."""

IMPULSE: dict[str, Any] = {"kind": "impulse", "duration": 0.04, "force": [0.004, 0.0, 0.0],
                           "torque": [2.0e-5, 0.0, 0.0]}
"""The jerk of configs/scenarios/fault_flip_impulse.toml (its `at` set per flight)."""

NN_IMPULSE_GAIN = 3.0
"""The nn flip's jerk is IMPULSE times this, so that it leaves the policy's tube for good and
the hand-over is tested. With IMPULSE itself the policy rode the jerk out in 2 of ~35
real-time flights (back inside before exit_after_s); at 1.5x all of 12 measured flights left
the tube. Since the flip's monitor holds the expert's excursions over 32 training rigs (its
tilt and rate bounds wider), the policy rides IMPULSE out in lockstep and 1.5x in real time
(one flight of `make test`); at 2x the lockstep flight leaves it at t = 2.284 s and the
fallback lands upright (1.5x: 2.287 s, 3x: 2.231 s), but in real time the policy still rode
2x out in 1 of 20 flights beside two busy processes (the jerk lands at the wall clock's
moment, not the lockstep's). At 3x it leaves in lockstep on emulator seeds 0-5 and the
fallback lands every one."""


def inverted_time(ref: Any) -> float:
    """Time (s) at which a reference's body z points most downward."""
    q = ref.x[:, 6:10]
    b3z = 1.0 - 2.0 * (q[:, 1] ** 2 + q[:, 2] ** 2)
    return float(ref.t[int(np.argmin(b3z))])
