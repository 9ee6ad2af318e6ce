"""The unmodelled physical layers: tether, downwash, ground effect, counter-torque, flapping
ripple, DAC quantization and amplifier errors."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from plant_emulator import load_scenario
from plant_emulator.actuation import AmplifierChain, AmplifierScenario
from plant_emulator.environment import AeroModel, TetherModel, catenary_end_force, ground_gain
from tests.support.emulator import Driver, airborne, make_core, scenario, volts_for

G = 9.81
NOMINAL = load_scenario("nominal")


def test_nominal_has_every_layer_and_ideal_none() -> None:
    n, i = NOMINAL, load_scenario("ideal")
    assert n.tether.enabled and n.tether.linear_density > 0 and n.tether.drag > 0
    assert n.aero.downwash_loss == 0.05 and n.aero.ground_radius > 0
    assert n.aero.rate_lift_sensitivity > 0 and n.ripple.lift_2f > 0
    assert n.amplifier.dac_bits == 16
    assert not i.tether.enabled and i.aero.downwash_loss == 0 and i.aero.ground_radius == 0
    assert i.aero.rate_lift_sensitivity == 0 and i.ripple.lift_2f == i.ripple.lateral_1f == 0
    assert i.amplifier.dac_bits == 0
    for name in ("mapping_error_33", "wind_160", "mapping_error_33_wind_160", "model_error"):
        s = load_scenario(name)
        assert (s.tether, s.aero, s.ripple, s.amplifier) == (n.tether, n.aero, n.ripple,
                                                             n.amplifier)


# ------------------------------------------------------------------ tether


@pytest.mark.parametrize("b,h", [(0.05, 0.9), (0.3, 0.85), (1.0, 0.5), (1.2, -0.3)])
def test_catenary_end_forces_balance_the_cable_weight(b: float, h: float) -> None:
    w, length = 3e-4, 2.0
    h1, v1, u = catenary_end_force(b, h, length, w)
    h2, v2, _ = catenary_end_force(b, -h, length, w)  # the same cable seen from the other end
    assert h1 == pytest.approx(h2, rel=1e-9)
    assert v1 + v2 == pytest.approx(-w * length, rel=1e-9)  # ends carry the whole weight
    a = b / (2 * u)
    assert 2 * a * math.sinh(b / (2 * a)) == pytest.approx(math.sqrt(length**2 - h**2), rel=1e-9)


def test_catenary_vertical_limit_is_the_hanging_loop() -> None:
    w, length, h = 3e-4, 2.0, 0.9
    hz, vz, _ = catenary_end_force(1e-5, h, length, w)
    assert vz == pytest.approx(-0.5 * w * (length - h), rel=1e-4) and hz < 1e-7
    assert catenary_end_force(0.0, h, length, w)[1] == pytest.approx(-0.5 * w * (length - h))


def test_tether_force_and_torque_in_the_core() -> None:
    sc = scenario("ideal", tether=dataclasses.replace(NOMINAL.tether, snag_rate=0.0,
                                                      bend_stiffness=0.0, drag=0.0))
    q = (math.cos(0.1), math.sin(0.1), 0.0, 0.0)  # rolled 11.5 deg
    core = make_core(sc, x0=airborne(0.2, q=q))
    core.advance(0.001)
    assert core.tether is not None
    f, tq = core.tether.force, core.tether.torque
    # carried weight: ~ the loop below the robot, a couple of percent of the robot's weight
    assert -0.025 < f[2] / (core.params.mass * G) < -0.015
    assert np.linalg.norm(f[0:2]) < 0.1 * abs(f[2])
    # torque = r_att x F in the body frame
    rot = np.array([[1, 0, 0], [0, math.cos(0.2), -math.sin(0.2)],
                    [0, math.sin(0.2), math.cos(0.2)]])
    r = np.asarray(sc.tether.attach)
    assert np.allclose(tq, np.cross(r, rot.T @ f), rtol=1e-3, atol=1e-12)
    assert tq[0] < 0  # attached below the centre of mass: pendulum-stable, rights the roll
    assert np.allclose(core.f_ext, f) and np.allclose(core.tau_ext, tq)


def test_tether_drag_opposes_motion() -> None:
    sc = scenario("ideal", tether=dataclasses.replace(NOMINAL.tether, snag_rate=0.0))
    still = make_core(sc, x0=airborne(0.2))
    moving = make_core(sc, x0=airborne(0.2, v=(1.0, 0.0, 0.0)))
    still.advance(1e-3)
    moving.advance(1e-3)
    assert still.tether is not None and moving.tether is not None
    dfx = moving.tether.force[0] - still.tether.force[0]
    assert dfx == pytest.approx(-sc.tether.drag * 1.0, rel=0.05)


def test_snags_pull_towards_the_anchor() -> None:
    tsc = dataclasses.replace(NOMINAL.tether, snag_rate=5.0, snag_duration=0.05)
    model = TetherModel(tsc, G, np.random.default_rng(3))
    x = airborne(0.2).tolist()
    base = np.array(TetherModel(dataclasses.replace(tsc, snag_rate=0.0), G,
                                np.random.default_rng(3)).wrench(x, 0.0, [0.0, 0.0, 0.0])[0])
    pulls = []
    for i in range(2000):
        t = i * 1e-3
        model.update(x, t)
        f = np.array(model.wrench(x, t, [0.0, 0.0, 0.0])[0])
        pulls.append(f - base)
    d = np.asarray(tsc.anchor) - np.array([0.0, 0.0, 0.2 + tsc.attach[2]])
    along = np.array(pulls) @ (d / np.linalg.norm(d))
    assert 3 <= model.snags <= 20  # Poisson, 10 expected in 2 s
    assert along.max() <= tsc.snag_force * (1 + 1e-9)
    assert along.max() >= 0.5 * tsc.snag_force
    assert np.all(along > -1e-12)
    assert 0.05 < np.mean(along > 1e-9) < 0.8  # active only during snags


def test_a_flip_can_wrap_the_tether() -> None:
    tsc = dataclasses.replace(NOMINAL.tether, wrap_probability=1.0, wrap_duration=0.3)
    model = TetherModel(tsc, G, np.random.default_rng(0))
    up = airborne(0.2).tolist()
    inverted = airborne(0.2, q=(0.0, 1.0, 0.0, 0.0)).tolist()
    model.update(up, 0.0)
    assert model.flips == 0 and model.lift_scale(0.0) == (-1, 1.0)
    model.update(inverted, 0.1)
    model.update(up, 0.2)
    assert model.flips == 1 and model.wraps == 1
    i, k = model.lift_scale(0.2 + 1e-6)
    assert 0 <= i < 4 and k == pytest.approx(1.0 - tsc.wrap_lift_loss)
    assert model.lift_scale(model.wrapped_until + 1e-6) == (-1, 1.0)


# ------------------------------------------------------------------ aerodynamics


def test_downwash_loss_ramps_with_lagged_descent_speed() -> None:
    a = AeroModel(NOMINAL.aero)
    tau = NOMINAL.aero.downwash_tau
    x = airborne(0.5, v=(0.0, 0.0, -1.0)).tolist()
    k = [a.thrust_factor(x, [0.0, 0.0, 0.0], 1e-3) for _ in range(int(tau / 1e-3))]
    g = ground_gain(0.5, NOMINAL.aero)
    assert k[-1] / g == pytest.approx(1 - 0.05 * (1 - math.exp(-1)), rel=1e-3)
    for _ in range(500):
        kk = a.thrust_factor(x, [0.0, 0.0, 0.0], 1e-3)
    assert kk / g == pytest.approx(0.95, rel=1e-9)
    half = AeroModel(NOMINAL.aero)
    xh = airborne(0.5, v=(0.0, 0.0, -0.5)).tolist()
    for _ in range(500):
        kh = half.thrust_factor(xh, [0.0, 0.0, 0.0], 1e-3)
    assert kh / g == pytest.approx(0.975, rel=1e-6)
    climb = AeroModel(NOMINAL.aero)
    xc = airborne(0.5, v=(0.0, 0.0, 1.0)).tolist()
    for _ in range(100):
        kc = climb.thrust_factor(xc, [0.0, 0.0, 0.0], 1e-3)
    assert kc == pytest.approx(g)


def test_ground_effect_fades_within_two_body_lengths() -> None:
    sc = NOMINAL.aero
    r, hw = sc.ground_radius, sc.wing_height
    assert ground_gain(0.0, sc) == pytest.approx(1 / (1 - (r / (4 * hw)) ** 2))
    zs = np.linspace(0.0, 0.2, 50)
    gains = np.array([ground_gain(z, sc) for z in zs])
    assert np.all(np.diff(gains) < 0) and 1.02 < gains[0] < 1.1
    assert ground_gain(0.08, sc) < 1.003  # two body lengths (4 cm robot)


def test_counter_torque_damps_body_rates_at_the_predicted_rate() -> None:
    aero = dataclasses.replace(load_scenario("ideal").aero, rate_damping=(2e-7, 2e-7, 0.0),
                               rate_lift_sensitivity=0.12)
    sc = scenario("ideal", aero=aero)
    x0 = airborne(0.5)
    x0[10] = 0.2  # rad/s roll rate
    core = make_core(sc, x0=x0)
    d = Driver(core)
    f = core.params.mass * G / 4
    d.hold(volts_for(np.full(4, f)), 0.05)
    w0, t0 = core.x[10], core.t
    d.hold(volts_for(np.full(4, f)), 0.15)
    c = 2e-7 + 0.12 * core.params.arm_x ** 2 * 4 * f
    expect = w0 * math.exp(-c / core.params.inertia[0] * (core.t - t0))
    assert core.x[10] == pytest.approx(expect, rel=0.01)
    ref = make_core(scenario("ideal"), x0=x0)
    Driver(ref).hold(volts_for(np.full(4, f)), 0.15)
    assert ref.x[10] > 0.19  # the controller's model barely damps it


# ------------------------------------------------------------------ flapping ripple


def test_ripple_vibration_amplitude_and_zero_mean() -> None:
    sc = scenario("ideal", ripple=NOMINAL.ripple)
    core = make_core(sc, x0=airborne(0.5))
    d = Driver(core)
    f = core.params.mass * G / 4
    d.hold(volts_for(np.full(4, f)), 0.1)
    t = core.t
    period = 1.0 / 330.0
    off = []
    for k in range(1, 65):
        core.advance(t + k * period / 64)
        off.append(core.x - core.body.mean_state_at(core.t))
    dev = np.array(off)
    dz = dev[:, 2]
    w = 2 * math.pi * 330
    a2 = sc.ripple.lift_2f * 4 * f / core.params.mass
    assert (dz.max() - dz.min()) / 2 == pytest.approx(a2 / (4 * w * w), rel=0.02)
    assert 1e-8 < (dz.max() - dz.min()) < 1e-5  # sub-micrometre, far below Vicon noise
    # zero mean over a cycle: the vibration rides on the mean motion
    assert np.all(np.abs(dev[:, 0:3].mean(axis=0)) < 0.05 * np.abs(dev[:, 0:3]).max())
    assert np.abs(dev[:, 10:13]).max() > 0  # the body rates vibrate too
    ideal = make_core(scenario("ideal"), x0=airborne(0.5))
    Driver(ideal).hold(volts_for(np.full(4, f)), 0.1)
    assert np.array_equal(ideal.x, ideal.x_mean) or np.allclose(ideal.x, ideal.x_mean)


def test_no_ripple_on_the_floor() -> None:
    core = make_core(scenario("ideal", ripple=NOMINAL.ripple))
    Driver(core).hold(volts_for(np.full(4, 0.5 * core.params.mass * G / 4)), 0.05)
    assert core.contact and np.array_equal(core.x, core.x_mean)


# ------------------------------------------------------------------ DAC and amplifiers


def test_dac_quantization_and_amplifier_errors() -> None:
    amp = AmplifierChain(NOMINAL.amplifier, 200.0, 10.0)
    lsb = 10.0 / 65535 * 200.0
    a = np.array([1000.0, 1000.0, 1000.0, 1000.0]) + 0.37 * lsb
    v = amp.output(a)
    g = 200.0 * (1 + np.asarray(NOMINAL.amplifier.gain_error))
    codes = (v - np.asarray(NOMINAL.amplifier.offset)) / g / (10.0 / 65535)
    assert np.allclose(codes, np.round(codes), atol=1e-6)
    assert np.allclose(v, np.round(a / lsb) * lsb * g / 200.0 + NOMINAL.amplifier.offset)
    assert np.all(amp.output(np.zeros(4)) == 0.0)  # an idle channel drives nothing
    ideal = AmplifierChain(AmplifierScenario(0, (0.0,) * 4, (0.0,) * 4), 200.0, 10.0)
    assert np.array_equal(ideal.output(a), a)


def test_amplifier_gain_error_reaches_the_lift() -> None:
    sc = scenario("ideal", amplifier=AmplifierScenario(0, (0.01, 0.0, 0.0, 0.0),
                                                       (0.0,) * 4))
    core = make_core(sc)
    d = Driver(core)
    v = volts_for(np.full(4, 1e-3))
    d.hold(v, 0.02)
    assert core.f_sat[1] == pytest.approx(1e-3, rel=1e-9)
    assert core.f_sat[0] == pytest.approx(float(core.true_bank.forces(v * [1.01, 1, 1, 1])[0]))
    assert core.f_sat[0] > 1.02e-3
