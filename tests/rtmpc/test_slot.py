"""The NMPC fed the network's yaw-free state (AlignedNmpcController) and the emulator events a
lockstep flight's metrics list (plant_events)."""

from __future__ import annotations

import math
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from hil import plant_events
from rtmpc.cli import main
from rtmpc.evaluation import format_event
from rtmpc.expert import AlignedNmpcController, NmpcController


class StandIn:
    """Records the states it is asked to solve from; returns a fixed u0 (NN frame)."""

    def __init__(self, u0: np.ndarray) -> None:
        self.u0 = np.asarray(u0, dtype=float)
        self.seen: list[np.ndarray] = []
        self.cfg = SimpleNamespace(step=0.05)

    def reset(self) -> None:
        self.seen.clear()

    def solve(self, x: np.ndarray, t: float, ref: Any) -> Any:
        self.seen.append(np.array(x))
        return SimpleNamespace(u0=self.u0.copy(), U=self.u0[None, :], t=t,
                               stats=SimpleNamespace(success=True))


def yawed(psi: float) -> np.ndarray:
    return np.array([math.cos(psi / 2), 0.0, 0.0, math.sin(psi / 2)])


REF: Any = SimpleNamespace(duration=1.0)  # only its duration is read
R1 = np.tile([1.0, 0.0, 0.0], (201, 1))  # the expert's body x-axis: world x throughout


def test_aligned_nmpc_sees_the_expert_heading_and_turns_its_torque_into_the_body() -> None:
    nm = StandIn(np.array([7.0e-3, 1.0e-5, 0.0]))
    c = AlignedNmpcController(nm, REF, R1, 0.005)
    psi = math.radians(90.0)
    w = np.array([0.3, -0.2, 0.5])
    u = c(np.zeros(3), np.zeros(3), yawed(psi), w, 0.0)
    x = nm.seen[-1]
    # the NMPC is shown the body turned back onto world x: no yaw left, rates in that frame
    assert np.allclose(np.abs(x[6:10]), [1.0, 0.0, 0.0, 0.0], atol=1e-12)
    assert np.allclose(x[10:13], [0.3 * math.cos(psi) - (-0.2) * math.sin(psi),
                                  0.3 * math.sin(psi) + (-0.2) * math.cos(psi), 0.5])
    # a roll torque about world x (the NN frame's x) is, for a body yawed by +90 deg, a torque
    # about body -y; thrust is untouched
    assert u[0] == pytest.approx(7.0e-3)
    assert np.allclose(u[1:], [0.0, -1.0e-5], atol=1e-18)
    # the plain NMPC is handed the yawed state and applies its torque as given
    nm2 = StandIn(np.array([7.0e-3, 1.0e-5, 0.0]))
    u2 = NmpcController(nm2, REF)(np.zeros(3), np.zeros(3), yawed(psi), w, 0.0)
    assert np.allclose(nm2.seen[-1][6:10], yawed(psi)) and np.allclose(u2[1:], [1.0e-5, 0.0])
    # ... and beside a policy's monitor (aligned=False) likewise, while the rate the monitor
    # checks is the aligned one
    nm3 = StandIn(np.array([7.0e-3, 1.0e-5, 0.0]))
    c3 = AlignedNmpcController(nm3, REF, R1, 0.005, aligned=False)
    u3 = c3(np.zeros(3), np.zeros(3), yawed(psi), w, 0.0)
    assert np.allclose(nm3.seen[-1][6:10], yawed(psi)) and np.allclose(u3[1:], [1.0e-5, 0.0])
    assert np.allclose(c3.omega_nn, x[10:13])


def test_aligned_nmpc_holds_its_nn_frame_command_between_solves() -> None:
    nm = StandIn(np.array([7.0e-3, 0.0, 2.0e-5]))
    c = AlignedNmpcController(nm, REF, R1, 0.005)
    c(np.zeros(3), np.zeros(3), yawed(0.0), np.zeros(3), 0.0)
    # 1 ms later, no new solve, but the body has yawed: the held NN-frame torque is turned
    # with the body's present heading (as the network's output would be)
    u = c(np.zeros(3), np.zeros(3), yawed(math.pi), np.zeros(3), 0.001)
    assert len(nm.seen) == 1
    assert np.allclose(u[1:], [0.0, -2.0e-5], atol=1e-18)


def test_plant_events_keep_the_disturbances_at_trajectory_time() -> None:
    ev = [{"t": 0.9, "kind": "takeoff"},
          {"t": 5.399, "kind": "tether_wrap", "module": 1, "duration": 0.095},
          {"t": 0.5, "kind": "tether_snag", "force": 1e-3, "duration": 0.03},
          {"t": 7.0, "kind": "fault", "fault": "mocap_outage"}]
    out = plant_events(ev, 1.0)
    assert [e["kind"] for e in out] == ["tether_wrap", "tether_snag", "fault"]
    assert out[0]["t_traj"] == pytest.approx(4.399) and out[0]["module"] == 1
    assert out[1]["t_traj"] is None          # before tracking began
    assert "t" not in out[0]
    assert format_event(out[0]) == "tether_wrap t=4.399 s (module 1, 0.095 s)"
    assert format_event(out[1]) == "tether_snag before tracking (0.030 s)"
    assert format_event(out[2]) == "fault t=6.000 s (mocap_outage)"
    assert plant_events(ev, None)[0]["t_traj"] is None


def test_eval_cli_nmpc_options_need_a_policy(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["eval", "--expert", "saccade", "--nmpc"]) == 2
    assert "give POLICY" in capsys.readouterr().out
    assert main(["eval", "saccade", "--aligned"]) == 2
    assert "--aligned goes with --nmpc" in capsys.readouterr().out
