"""Expert-gated DAgger rollouts (rtmpc.imitation.gated): who flies when, and a gated lockstep
flight."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from flight_server.control import TubeConfig, TubeMonitor
from hil.evaluate import fly
from rtmpc.evaluation import placeholder_policy
from rtmpc.imitation import DaggerConfig, Gate, GatedController
from tests.rtmpc.test_eval import head_reference

Q1 = np.array([1.0, 0.0, 0.0, 0.0])


class _Const:
    """A stand-in controller answering a constant u and counting its calls."""

    def __init__(self, u: float) -> None:
        self.u = np.full(3, u)
        self.omega_nn = np.zeros(3)
        self.calls = 0
        self.solves = 0

    def __call__(self, p: np.ndarray, v: np.ndarray, q: np.ndarray, omega: np.ndarray,
                 t: float, out: np.ndarray | None = None) -> np.ndarray:
        self.calls += 1
        self.solves += 1
        if out is None:
            out = np.empty(3)
        out[:] = self.u
        return out


def _monitor(half_m: float = 0.01) -> TubeMonitor:
    t = np.arange(0.0, 2.0 + 1e-9, 0.005)
    xp = np.zeros((t.size, 12))
    xp[:, 2] = 0.5                       # centre 0.5 m up: above min_height, checked
    xp[:, 6:9] = np.pi / 2               # the tilt angles of an upright body
    dxp = np.full(12, 100.0)
    dxp[0:3] = half_m
    return TubeMonitor(TubeConfig(exit_after_s=0.0), t, xp, dxp)


def test_expert_takes_over_outside_and_hands_back_inside_half_the_tube() -> None:
    pol, exp = _Const(1.0), _Const(2.0)
    g = GatedController(pol, exp, _monitor(0.01), release=0.5, hold_s=0.02)  # type: ignore[arg-type]
    z = np.zeros(3)
    up = np.array([0.0, 0.0, 0.5])

    def at(dx: float, t: float) -> float:
        return float(g(up + np.array([dx, 0, 0]), z, Q1, z, t)[0])

    assert at(0.0, 0.0) == 1.0 and at(0.009, 0.005) == 1.0         # inside: the policy
    assert at(0.011, 0.010) == 2.0 and g.handovers == 1             # out: the expert
    assert at(0.002, 0.015) == 2.0                                  # inside, but hold_s
    assert at(0.007, 0.035) == 2.0                                  # past hold, not in half
    assert at(0.004, 0.040) == 1.0                                  # inside half: handed back
    assert at(0.012, 0.045) == 2.0 and g.handovers == 2
    # the policy answers every tick (its frame state stays current), the expert when gated
    assert pol.calls == 7 and exp.calls == 4 and g.ticks == 7 and g.expert_ticks == 4
    assert g.expert_share == pytest.approx(4 / 7)


def test_gate_arguments_are_checked() -> None:
    with pytest.raises(ValueError):
        GatedController(_Const(1), _Const(2), _monitor(), release=0.0)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        DaggerConfig(gate=-1.0)
    with pytest.raises(ValueError):
        DaggerConfig(gate=1.0, gate_release=1.5)


@pytest.mark.timeout(300)
def test_gated_rollout_keeps_a_policy_that_cannot_climb_on_the_reference() -> None:
    """A policy holding u_ref(0) (no thrust: the reference rests at t = 0) never lifts off:
    alone it stays behind the climbing reference; gated at a 2 cm tube, the NMPC takes over
    each time it falls out and the flight follows the reference to its end. The server's
    takeoff anchor is off here: it shows a robot on the floor no horizontal error by design
    (tests/flight_server/test_anchor.py), and this robot stays on the floor for as long as the
    gate lets it."""
    from flight_server.core import FlightCore, build_core
    from hil import DEFAULT_CONFIG
    from robot_model import load_robot_params
    from rtmpc.expert import Nmpc, load_nmpc_config

    def core_without_anchor() -> FlightCore:
        core = build_core(DEFAULT_CONFIG)
        core.anchor = None
        return core

    ref = head_reference()
    art = placeholder_policy(ref)
    dxp = np.full(12, 100.0)
    dxp[0:3] = 0.02
    art = replace(art, dxp=dxp)
    alone = fly(ref, policy=art, seed=1, tube=False, core=core_without_anchor())
    nmpc = Nmpc(load_nmpc_config(), load_robot_params())
    make = Gate(nmpc, ref, art, 1.0)
    f = fly(ref, policy=art, controller=make, seed=1, tube=False, core=core_without_anchor())
    g = make.made[-1]
    assert g.handovers >= 1 and 0.1 < g.expert_share < 1.0 and g.expert.solves > 0

    def max_error(flight: object) -> float:
        t, x = flight.tracking_samples(0.005, ref.duration)  # type: ignore[attr-defined]
        i = np.clip(np.round(t / ref.dt).astype(int), 0, ref.t.size - 1)
        return float(np.max(np.linalg.norm(x[:, 0:3] - ref.x[i, 0:3], axis=1)))

    # alone it falls behind by 8 cm and the server lands it before the end; gated it
    # follows the whole reference at under half that (measured: 8.2 and 3.7 cm)
    assert max_error(alone) > 0.06
    assert alone.tracking_samples(0.005, ref.duration)[0][-1] < ref.duration - 0.1
    assert max_error(f) < 0.5 * max_error(alone)
    assert f.tracking_samples(0.005, ref.duration)[0][-1] >= ref.duration - 0.01
