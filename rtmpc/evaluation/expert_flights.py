"""Lockstep flights of the NMPC expert in the policy's slot, with their metrics."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from flight_server.core import FlightCore
from hil import (
    evaluate_policy,
)
from protocol import PolicyArtifact, ReferenceArtifact
from robot_model import load_robot_params
from rtmpc.artifact import build_artifact
from rtmpc.expert import AlignedNmpcController, Nmpc, NmpcController, load_nmpc_config
from rtmpc.imitation import Normalization, Weights


def placeholder_policy(ref: ReferenceArtifact, x_mpc: np.ndarray | None = None,
                       u_mpc: np.ndarray | None = None) -> PolicyArtifact:
    """A zero-weight artifact that outputs u_ref(0): lets `fly` accept before the expert
    takes the policy slot (it never commands: the expert is installed with the request)."""
    n = 8
    x = ref.x if x_mpc is None else x_mpc
    u = ref.u if u_mpc is None else u_mpc
    layers = (np.zeros((n, 14)), np.zeros(n), np.zeros((n, n)), np.zeros(n), np.zeros((3, n)),
              np.zeros(3))
    norm = Normalization(np.zeros(14), np.ones(14), u[0].astype(float), np.ones(3))
    return build_artifact(ref.name, Weights(layers, norm, "tanh"), ref.dt, x, u,
                          np.ones(12), {"placeholder": True})


def evaluate_expert(ref: ReferenceArtifact, *, scenario: str = "nominal", seeds: list[int],
                    period: float = 0.005,
                    progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """metrics.json contents of the NMPC expert flown in the policy's slot (see the module)."""
    return _nmpc_flights(ref, placeholder_policy(ref),
                         lambda nmpc: NmpcController(nmpc, ref, period), label="expert",
                         scenario=scenario, seeds=seeds, tube=False, period=period,
                         progress=progress)


def evaluate_nmpc_in_slot(ref: ReferenceArtifact, policy: PolicyArtifact, *, aligned: bool,
                          scenario: str = "nominal", seeds: list[int], tube: bool = True,
                          period: float = 0.005,
                          progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """metrics.json contents of the NMPC flown in `policy`'s slot with its tube monitor (unless
    `tube` is false): seeing the full state, or with `aligned` the state the network sees
    (AlignedNmpcController, on the policy's r1_mpc). Controller label "expert" or
    "expert-aligned"; `expert_solves` / `expert_failures` count the solves."""
    return _nmpc_flights(
        ref, policy,
        lambda nmpc: AlignedNmpcController(nmpc, ref, policy.r1_mpc, policy.dt, period, aligned),
        label="expert-aligned" if aligned else "expert", scenario=scenario, seeds=seeds,
        tube=tube, period=period, progress=progress)


def _nmpc_flights(ref: ReferenceArtifact, policy: PolicyArtifact,
                  controller: Callable[[Any], NmpcController], *, label: str, scenario: str,
                  seeds: list[int], tube: bool, period: float,
                  progress: Callable[[int], None] | None) -> dict[str, Any]:
    """Flights of one NMPC (default configuration) in `policy`'s slot, a fresh
    `controller(nmpc)` per flight; metrics at the NMPC's rate with its solves counted."""
    nmpc = Nmpc(load_nmpc_config(), load_robot_params())
    ctl: list[NmpcController] = []

    def make(_core: FlightCore) -> NmpcController:
        ctl.append(controller(nmpc))
        return ctl[-1]

    out = evaluate_policy(ref, policy, scenario=scenario, seeds=seeds, tube=tube,
                          progress=progress, controller=make, label=label)
    out["rate_hz"] = 1.0 / period
    out["expert_solves"] = sum(c.solves for c in ctl)
    out["expert_failures"] = sum(c.failures for c in ctl)
    return out
