"""rtmpc.expert.demonstrations.EmulatorPlant: the NMPC flying the emulator's core in lockstep.

Each control step turns u into amplitudes with the flight server's AmplitudeAllocator, sends
them as an encoded DAC command and advances the emulator core (scenario nominal: actuator lag
and delay, mapping error, disturbances).
"""

from __future__ import annotations

import numpy as np
import pytest

from flight_server.control import AmplitudeAllocator
from robot_model import load_robot_params
from rtmpc.expert import (
    Demonstration,
    EmulatorPlant,
    KktSensitivity,
    Nmpc,
    lateral_move_reference,
    load_nmpc_config,
    run_demonstration,
)

PARAMS = load_robot_params()
REF = lateral_move_reference(PARAMS, distance=0.1, move=0.3, hold=0.1)  # 0.5 s, 10 cm


@pytest.fixture(scope="module")
def nmpc() -> Nmpc:
    return Nmpc(load_nmpc_config(), PARAMS)


@pytest.fixture(scope="module")
def flown(nmpc: Nmpc) -> tuple[Demonstration, EmulatorPlant]:
    plant = EmulatorPlant(PARAMS, "nominal")
    sens = KktSensitivity(nmpc.problem, nmpc.cfg.active_tol)
    demo = run_demonstration(nmpc, REF, plant, np.random.default_rng(5), sensitivity=sens)
    return demo, plant


def _ref_at(t: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(t, REF.t, REF.x[:, i]) for i in range(3)], axis=1)


def test_nmpc_tracks_a_short_move_on_the_emulator(flown) -> None:
    demo, plant = flown
    assert demo.t.size == 100 and demo.failures == 0
    assert np.all(np.isfinite(demo.K)) and np.all(demo.sensitivity_time > 0)
    err = np.linalg.norm(demo.x_mpc[:, 0:3] - _ref_at(demo.t), axis=1)
    end = np.linalg.norm(demo.x_final[0:3] - REF.x[-1, 0:3])
    # the move is 10 cm; the NMPC has no integral action, so the scenario's unmodelled
    # biases (mapping error, tether, disturbance walks) leave a slow drift of ~1 cm in 0.5 s
    assert err.max() < 0.02 and end < 0.02
    assert demo.x_final[0] > 0.09  # it did move
    assert plant.crash is None
    # the emulator is not the model: its states differ from an RK4 step of the model
    from robot_model import rk4_step

    pred = np.array([rk4_step(demo.x_mpc[k], demo.u_mpc[k], demo.dt, PARAMS)
                     for k in range(demo.t.size - 1)])
    assert np.max(np.abs(pred[:, 0:3] - demo.x_mpc[1:, 0:3])) > 1e-7


def test_without_imperfections_the_emulator_tracks_like_the_model(nmpc: Nmpc) -> None:
    demo = run_demonstration(nmpc, REF, EmulatorPlant(PARAMS, "ideal"),
                             np.random.default_rng(5))
    err = np.linalg.norm(demo.x_mpc[:, 0:3] - _ref_at(demo.t), axis=1)
    assert demo.failures == 0 and err.max() < 0.003


def test_inputs_reach_the_dac_through_the_servers_allocator(flown) -> None:
    demo, plant = flown
    core = plant.core
    assert core is not None
    assert plant.commands == demo.t.size
    assert not core.bad_commands  # every command decoded and accepted
    expected = AmplitudeAllocator(plant.bank, PARAMS)(demo.u_mpc[-1])
    np.testing.assert_allclose(plant.last_amplitudes, expected, rtol=0, atol=1e-12)
    # a flapping cycle (3 ms) starts within each 5 ms step, so the DAC drives the latest
    np.testing.assert_allclose(core.amplitudes, expected, rtol=0, atol=1e-12)
    assert np.all(expected > 0) and np.all(expected <= plant.bank.v_max)


def test_emulator_demonstration_is_deterministic(nmpc: Nmpc, flown) -> None:
    demo, _ = flown
    again = run_demonstration(nmpc, REF, EmulatorPlant(PARAMS, "nominal"),
                              np.random.default_rng(5), duration=0.1)
    np.testing.assert_array_equal(again.x_mpc, demo.x_mpc[:20])
    other = run_demonstration(nmpc, REF, EmulatorPlant(PARAMS, "nominal"),
                              np.random.default_rng(6), duration=0.1)
    assert not np.array_equal(other.x_mpc[1:], demo.x_mpc[1:20])


def test_step_before_reset_is_refused() -> None:
    with pytest.raises(RuntimeError, match="before reset"):
        EmulatorPlant(PARAMS, "nominal").step(np.array([PARAMS.weight, 0.0, 0.0]), 0.005)
