"""Expert-gated rollouts for DAgger: the policy flies, the NMPC takes over near the tube's edge.

A DAgger rollout of a policy that strays visits states far outside its tube (a figure-8 policy
10-30 cm off, a flip policy tumbling), and fine-tuning on those pulls the policy away from
the states it must fly. Gated, the rollout stays where the deployed policy is meant to be:
while the state (the estimate, as the server's tube monitor sees it) is inside `gate` x the
tube, the policy flies; when it leaves, the NMPC (rtmpc.evaluate.NmpcController, 200 Hz from
the same estimate) takes over, and hands back once the state is inside `release` x the
gate's tube again and it has held the robot for at least `hold_s`. Every state visited is
relabelled by the NMPC as before, so the data hold the policy's drift to the edge and the
expert's recovery from it (the expert-gated variant of DAgger, HG-DAgger, Kelly et al. 2019).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from flight_server.control import TubeMonitor
from flight_server.core import FlightCore
from protocol import PolicyArtifact, ReferenceArtifact
from rtmpc.expert import NmpcController


class GatedController:
    """In the policy's slot of a core: `policy` (a PolicyRuntime) or the expert.

    gate: scale on the tube's half-widths at which the expert takes over (> 0); release: the
    fraction of that tube the state must be back inside before the policy flies again, in
    (0, 1]; hold_s: shortest expert stretch (s of trajectory time). `expert_ticks` /
    `ticks` count the calls the expert / anyone answered; `handovers` the take-overs.
    """

    def __init__(self, policy: Any, expert: NmpcController, monitor: TubeMonitor, *,
                 release: float = 0.5, hold_s: float = 0.1) -> None:
        if not 0.0 < release <= 1.0:
            raise ValueError(f"release must be in (0, 1], got {release}")
        if hold_s < 0.0:
            raise ValueError(f"hold_s must be >= 0, got {hold_s}")
        self.policy = policy
        self.expert = expert
        self.monitor = monitor
        self.release = release
        self.hold_s = hold_s
        self.ticks = 0
        self.expert_ticks = 0
        self.handovers = 0
        self._since: float | None = None   # trajectory time the expert took over

    @property
    def omega_nn(self) -> np.ndarray:
        """Body rates in the NN frame (3,), rad/s: the policy runtime's (the core's monitor
        reads them)."""
        return np.asarray(self.policy.omega_nn)

    @property
    def expert_share(self) -> float:
        """Fraction of the calls the expert answered."""
        return self.expert_ticks / self.ticks if self.ticks else 0.0

    def __call__(self, p: np.ndarray, v: np.ndarray, q: np.ndarray, omega: np.ndarray,
                 t: float, out: np.ndarray | None = None) -> np.ndarray:
        out = self.policy(p, v, q, omega, t, out=out)   # also updates policy.omega_nn
        st = self.monitor.update(t, p, v, q, self.policy.omega_nn, t)
        self.ticks += 1
        if self._since is None:
            if not st.inside:
                self._since = t
                self.handovers += 1
        elif t - self._since >= self.hold_s and st.margin >= 1.0 - self.release:
            self._since = None
        if self._since is not None:
            self.expert_ticks += 1
            out[:] = self.expert(p, v, q, omega, t)
        return out


class Gate:
    """`controller=` for rtmpc.evaluate.fly: wraps the core's policy runtime of `art` in a
    GatedController whose monitor is the core's tube monitor config at `gate` x its scale,
    firing at once; `made` keeps the controllers built (one per flight)."""

    def __init__(self, nmpc: Any, ref: ReferenceArtifact, art: PolicyArtifact, gate: float, *,
                 release: float = 0.5, hold_s: float = 0.1) -> None:
        if gate <= 0.0:
            raise ValueError(f"gate must be > 0, got {gate}")
        self.nmpc, self.ref, self.art = nmpc, ref, art
        self.gate, self.release, self.hold_s = gate, release, hold_s
        self.made: list[GatedController] = []

    def __call__(self, core: FlightCore) -> GatedController:
        cfg = core.ctrl_cfg.tube
        mon = TubeMonitor.from_artifact(
            replace(cfg, scale=cfg.scale * self.gate, exit_after_s=0.0), self.art)
        policy = core.flight.policy
        if policy is None:
            raise RuntimeError("gated rollout: the core has no policy runtime in TRACKING")
        g = GatedController(policy, NmpcController(self.nmpc, self.ref), mon,
                            release=self.release, hold_s=self.hold_s)
        self.made.append(g)
        return g
