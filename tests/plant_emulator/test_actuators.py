"""Actuator chain: exact Butterworth, step response (rise time, delay), latching at cycles."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm

from plant_emulator.actuation import ActuatorFilterBank, butterworth_step, butterworth_transition
from tests.support.emulator import Driver, airborne, make_core, scenario, volts_for


@pytest.mark.parametrize("dt", [1e-5, 2.5e-4, 1e-3, 7e-3])
def test_transition_is_the_matrix_exponential(dt: float) -> None:
    w = 2 * np.pi * 90.0
    a = np.array([[0.0, 1.0], [-w * w, -np.sqrt(2) * w]])
    phi = np.array(butterworth_transition(w, dt)).reshape(2, 2)
    assert phi == pytest.approx(expm(a * dt), rel=1e-10, abs=1e-13)


def test_filter_bank_is_exact_across_input_changes() -> None:
    w = 2 * np.pi * 100.0
    bank = ActuatorFilterBank(w, 0.0)
    bank.schedule(0.00123, np.array([1.0, 2.0, 0.0, 0.5]))
    bank.schedule(0.00731, np.array([0.0, 2.0, 1.0, 0.5]))
    for t in np.linspace(0.0, 0.02, 37):
        y = bank.advance_to(float(t))
        s1 = butterworth_step(w, np.array(t - 0.00123))
        s2 = butterworth_step(w, np.array(t - 0.00731))
        expect = np.array([s1 - s2, 2 * s1, s2, 0.5 * s1])
        assert y == pytest.approx(expect, abs=1e-12)


def _step_run(substep: float) -> tuple[np.ndarray, np.ndarray, float, float, float]:
    sc = scenario("ideal", actuator={"cutoff_hz": 100.0, "delay": 0.0025}, substep=substep)
    core = make_core(sc, x0=airborne(0.5))
    d = Driver(core)
    core.advance(0.01)
    f = np.full(4, 2.0e-3)
    d.command(volts_for(f), core.t)
    t_latch = core.dac.next_cycle_time
    ts, fs = [], []
    while core.t < 0.04 - 1e-12:
        core.advance(core.t + substep)
        ts.append(core.t)
        fs.append(core.forces[0])
    return np.array(ts), np.array(fs), t_latch, sc.actuator.omega_c, f[0]


def test_step_response_rise_time_and_delay() -> None:
    h = 1e-4
    t, f, t_latch, w, f_target = _step_run(h)
    y = f / f_target
    # the response is the analytic Butterworth step, delayed by exactly t_d, at every sample
    assert y == pytest.approx(butterworth_step(w, t - t_latch - 0.0025), abs=1e-9)
    onset = t[np.argmax(y > 0.0)]
    assert 0.0 < onset - (t_latch + 0.0025) <= h  # delay exact to one substep
    t10 = np.interp(0.1, y[: np.argmax(y)], t[: np.argmax(y)])
    t90 = np.interp(0.9, y[: np.argmax(y)], t[: np.argmax(y)])
    # 10-90 % rise time of a 2nd-order Butterworth: 2.148 / omega_c (3.4 ms at 100 Hz)
    assert (t90 - t10) * w == pytest.approx(2.148, rel=0.01)


def test_amplitudes_change_only_at_cycle_starts() -> None:
    core = make_core(scenario("nominal"), x0=airborne(0.5), seed=4)
    rng = np.random.default_rng(9)
    d = Driver(core)
    cycle_times = []
    prev = core.amplitudes.copy()
    changes = 0
    t = 0.0
    while t < 0.3:
        if rng.random() < 0.3:  # commands at random times, for this or the following cycles
            d.command(rng.uniform(600.0, 1800.0, 4), t,
                      cycle=core.dac.k_next + int(rng.integers(0, 3)))
        k_before = core.dac.k_next
        t += float(rng.uniform(5e-5, 4e-4))
        core.advance(t)
        starts = [core.dac.cycle_host_time(k) for k in range(k_before, core.dac.k_next)]
        cycle_times.extend(starts)
        if not np.array_equal(core.amplitudes, prev):
            changes += 1
            assert starts, f"amplitudes changed at {t} with no cycle start in the interval"
        prev = core.amplitudes.copy()
    assert changes > 20
    period = np.diff(cycle_times)
    assert period == pytest.approx((1 / 330.0) / (1 + 30e-6), rel=1e-9)
