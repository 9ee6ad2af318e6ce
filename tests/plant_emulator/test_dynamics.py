"""Open-loop physics against analytic cases; ground contact; crashes; disturbances."""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant_emulator.actuation import butterworth_step
from plant_emulator.body.ground import AIR_DENSITY
from plant_emulator.environment import DisturbanceProcess, DisturbanceScenario, WindScenario
from tests.support.emulator import Driver, airborne, make_core, scenario, volts_for

G = 9.81


def _fall_time(z0: float) -> float:
    """Time to fall z0 (m) from rest with linear drag (k = c/m of Table S1), by bisection."""
    k = 0.002 / 8.0e-4
    lo, hi = 0.0, 2.0
    for _ in range(100):
        t = 0.5 * (lo + hi)
        z = z0 - (G / k) * (t - (1 - math.exp(-k * t)) / k)
        lo, hi = (t, hi) if z > 0 else (lo, t)
    return lo


def test_free_fall_matches_linear_drag_solution() -> None:
    core = make_core(scenario("ideal"), x0=airborne(1.0))
    core.advance(0.3)
    m, c = core.params.mass, core.params.drag_translational
    k = c / m
    t = 0.3
    vz = -(G / k) * (1 - math.exp(-k * t))
    z = 1.0 - (G / k) * (t - (1 - math.exp(-k * t)) / k)
    assert core.x[5] == pytest.approx(vz, abs=1e-9)
    assert core.x[2] == pytest.approx(z, abs=1e-9)
    assert np.allclose(core.x[[0, 1, 3, 4]], 0.0)


LAG = {"cutoff_hz": 100.0, "delay": 0.0025}  # the nominal actuator chain
# RK4 at 1 ms over an input whose second derivative jumps at the latch: a relative error of
# order (omega_c h)^2 / 48 of one step's impulse, ~1e-6..1e-5 of the result.
REL = 1e-5


def _reference(rhs, y0: float, t0: float, t1: float, n: int = 20000) -> float:
    """Fine scalar RK4 of y' = rhs(t, y)."""
    h = (t1 - t0) / n
    y, t = y0, t0
    for _ in range(n):
        k1 = rhs(t, y)
        k2 = rhs(t + 0.5 * h, y + 0.5 * h * k1)
        k3 = rhs(t + 0.5 * h, y + 0.5 * h * k2)
        k4 = rhs(t + h, y + h * k3)
        y += h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        t += h
    return y


def test_constant_thrust_climb_through_the_actuator_chain() -> None:
    core = make_core(scenario("ideal", actuator=LAG), x0=airborne(0.3))
    m, c = core.params.mass, core.params.drag_translational
    f = np.full(4, 1.5 * m * G / 4)
    d = Driver(core)
    d.command(volts_for(f), 0.0)
    t_s = core.dac.next_cycle_time + LAG["delay"]
    d.hold(volts_for(f), 0.2)
    w = core.scenario.actuator.omega_c

    def rhs(t: float, v: float) -> float:
        return 1.5 * G * float(butterworth_step(w, np.array(t - t_s))) - G - c / m * v

    assert core.x[5] == pytest.approx(_reference(rhs, 0.0, 0.0, 0.2), rel=REL)
    assert core.wrench[0] == pytest.approx(1.5 * m * G, rel=1e-6)
    assert core.wrench[1:] == pytest.approx([0.0, 0.0], abs=1e-15)


def test_pure_roll_torque_matches_scalar_ode() -> None:
    core = make_core(scenario("ideal", actuator=LAG), x0=airborne(0.5))
    p = core.params
    f0, dlt = p.mass * G / 4, 2.0e-4
    f = np.array([f0 - dlt, f0 + dlt, f0 + dlt, f0 - dlt])
    d = Driver(core)
    d.command(volts_for(f), 0.0)
    t_s = core.dac.next_cycle_time + LAG["delay"]
    d.hold(volts_for(f), 0.05)
    tau = 4 * p.arm_x * dlt
    assert core.wrench[1] == pytest.approx(tau, rel=1e-6)
    ixx, crot = p.inertia[0], p.drag_rotational
    w = core.scenario.actuator.omega_c

    def rhs(t: float, om: float) -> float:
        return (tau * float(butterworth_step(w, np.array(t - t_s))) - crot * om * abs(om)) / ixx

    assert core.x[10] == pytest.approx(_reference(rhs, 0.0, 0.0, 0.05), rel=REL)
    assert abs(core.x[11]) < 1e-12 and abs(core.x[12]) < 1e-12


def test_steady_wind_drags_the_robot() -> None:
    sc = scenario("ideal", wind={"speed": 1.6, "azimuth_deg": 45.0})
    core = make_core(sc, x0=airborne(0.5))
    core.advance(0.1)
    k = core.params.drag_translational / core.params.mass
    vh = 1.6 * (1 - math.exp(-k * 0.1)) / math.sqrt(2)
    assert core.x[3] == pytest.approx(vh, rel=1e-8)
    assert core.x[4] == pytest.approx(vh, rel=1e-8)


def test_mapping_error_and_saturation_use_true_maps() -> None:
    err = (0.33, -0.33, 0.2, -0.1)
    core = make_core(scenario("ideal", actuator={"mapping_error": err}), x0=airborne(0.5))
    f = np.full(4, 1.5e-3)
    d = Driver(core)
    d.hold(volts_for(f), 0.01)
    assert core.f_sat == pytest.approx(f * (1 + np.asarray(err)), rel=1e-9)
    d.hold(np.full(4, 1999.0), 0.02)  # above every V_max,i
    true_fmax = core.true_bank.f_max
    assert core.f_sat == pytest.approx(true_fmax, rel=1e-12)
    assert core.f_sat == pytest.approx(core.calibration.f_max * (1 + np.asarray(err)))


def test_plant_perturbation_applies() -> None:
    sc = scenario("ideal", plant={"mass_scale": 1.05, "inertia_scale": 1.15, "arm_scale": 0.95})
    core = make_core(sc)
    assert core.params.mass == pytest.approx(8.0e-4 * 1.05)
    assert core.params.inertia[2] == pytest.approx(8.76e-8 * 1.15)
    assert core.params.arm_y == pytest.approx(0.015 * 0.95)


# ------------------------------------------------------------------ ground


def test_rests_on_the_floor_while_thrust_below_weight() -> None:
    core = make_core(scenario("nominal", disturbance={"force_max": (0.0, 0.0, 0.0)}))
    w = core.params.mass * G
    d = Driver(core)
    zs = []
    for i in range(1, 501):
        d.command(volts_for(np.full(4, 0.9 * w / 4)), core.t)
        core.advance(i * 2e-3)
        zs.append(core.x.copy())
    xs = np.array(zs)
    assert np.all(xs[:, 2] == 0.0) and np.all(xs[:, 3:6] == 0.0)
    assert np.all(xs[:, 6:10] == np.array([1.0, 0, 0, 0]))
    assert core.contact and core.takeoffs == 0 and core.crash is None


def test_takes_off_when_thrust_exceeds_weight() -> None:
    core = make_core(scenario("ideal"))
    w = core.params.mass * G
    d = Driver(core)
    d.command(volts_for(np.full(4, 1.3 * w / 4)), 0.0)
    t_latch = core.dac.next_cycle_time
    d.hold(volts_for(np.full(4, 1.3 * w / 4)), 0.3)
    assert core.takeoffs == 1 and not core.contact
    ev = [e for e in core.drain_events() if e["kind"] == "takeoff"]
    # lift-off when F passes m g: step at t_latch, 10 kHz filter -> within two substeps
    assert t_latch <= float(ev[0]["t"]) <= t_latch + 2 * core.h  # type: ignore[arg-type]
    assert core.x[2] > 0.05


def test_drop_lands_without_tunnelling_or_bouncing() -> None:
    core = make_core(scenario("ideal"), x0=airborne(0.05))
    zs, vz = [], []
    for i in range(1, 401):
        core.advance(i * 1e-3)
        zs.append(core.x[2])
        vz.append(core.x[5])
    z = np.array(zs)
    assert np.all(z >= 0.0)
    touch = [e for e in core.events if e["kind"] == "touchdown"]
    assert len(touch) == 1 and core.crash is None
    # detected at the end of the substep in which it happens
    t_touch = float(touch[0]["t"])  # type: ignore[arg-type]
    assert 0.0 <= t_touch - _fall_time(0.05) <= core.h
    after = np.arange(1, 401) * 1e-3 > t_touch
    assert np.all(z[after] == 0.0) and np.all(np.array(vz)[after] == 0.0)


def test_hard_impact_is_a_crash_with_time() -> None:
    core = make_core(scenario("ideal"), x0=airborne(0.2))  # hits at ~1.98 m/s > 1.5 m/s
    core.advance(0.5)
    assert core.crash is not None and core.crash.reason == "hard_impact"
    assert 0.0 <= core.crash.t - _fall_time(0.2) <= core.h
    assert core.x[2] == 0.0 and np.all(core.x[3:6] == 0.0)


def test_tilted_impact_is_a_crash() -> None:
    a = math.radians(75.0)
    core = make_core(scenario("ideal"),
                     x0=airborne(0.01, q=(math.cos(a / 2), math.sin(a / 2), 0.0, 0.0)))
    core.advance(0.2)
    assert core.crash is not None and core.crash.reason == "tilted_impact"
    assert core.crash.tilt_deg == pytest.approx(75.0, abs=0.5)


def test_leaving_the_arena_is_a_crash_and_freezes() -> None:
    core = make_core(scenario("ideal"), x0=airborne(1.0, v=(4.0, 0.0, 3.0)))
    core.advance(1.0)
    assert core.crash is not None and core.crash.reason == "left_arena"
    k = core.params.drag_translational / core.params.mass
    t_exit = -math.log(1 - 1.0 * k / 4.0) / k  # x(t) = v0/k (1 - e^-kt) reaches 1.0 m
    assert 0.0 <= core.crash.t - t_exit <= core.h
    x1 = core.x.copy()
    core.advance(1.2)
    assert np.array_equal(core.x, x1)


def test_friction_holds_and_strong_wind_slides() -> None:
    """A robot resting with its wings stopped feels the bluff-body drag of its airframe and
    stopped wings, not the flapping wings' counter-force of the flight model."""
    weak = make_core(scenario("ideal", wind={"speed": 2.2}))
    weak.advance(0.5)
    mu_mg = weak.scenario.ground.friction * weak.params.mass * G
    cda = weak.scenario.ground.rest_drag_area
    # 1/2 rho C_D A v^2 at 2.2 m/s (the 160 cm/s wind with a 4-sigma gust) = 1.7 mN < 4.4 mN;
    # the flight model's 0.002 N s/m would push with 4.4 mN
    assert 0.5 * AIR_DENSITY * cda * 2.2 ** 2 < 0.5 * mu_mg
    assert np.all(weak.x[0:2] == 0.0)
    strong = make_core(scenario("ideal", wind={"speed": 4.0}))
    strong.advance(0.5)
    assert strong.x[0] > 0.0 and strong.x[2] == 0.0  # 5.5 mN > 4.4 mN: slides on the floor
    m = strong.params.mass
    acc = (0.5 * AIR_DENSITY * cda * 16.0 - mu_mg) / m  # initial net acceleration
    assert acc > 0.0
    assert strong.x[0] < 0.5 * acc * 0.25 + 1e-9  # the drag falls as it picks up speed
    assert strong.x[0] > 0.5 * 0.5 * acc * 0.25


def test_a_flapping_robot_on_the_floor_feels_the_flight_drag() -> None:
    """On the floor the flight model's linear drag scales with the stroke, sqrt(F / m g): at
    hover thrust it is the model's exactly, with the wings stopped it is the bluff body's."""
    core = make_core(scenario("ideal"))
    body = core.body
    m, g = body.dyn.m, body.dyn.g
    body._va = [1.0, 0.0, 0.0]
    x = [0.0] * 13
    x[6] = 1.0
    assert body._rest_force(x, m * g) == (0.0, 0.0)
    assert body._rest_force(x, 1.5 * m * g) == (0.0, 0.0)
    fx, fy = body._rest_force(x, 0.0)
    cda = core.scenario.ground.rest_drag_area
    # model's -c (v - v_air) = +0.002 N removed, bluff body's +1/2 rho C_D A 1^2 added
    assert fx == pytest.approx(-0.002 + 0.5 * AIR_DENSITY * cda, rel=1e-12) and fy == 0.0
    fq, _ = body._rest_force(x, 0.25 * m * g)  # half the hover stroke: half of each
    assert fq == pytest.approx(0.5 * fx, rel=1e-12)


# ------------------------------------------------------------------ disturbances


def test_random_walks_are_bounded_with_configured_diffusion() -> None:
    dist = DisturbanceScenario((1e-4,) * 3, (2e-4,) * 3, (1e-6,) * 3, (1e-3,) * 3)
    wind = WindScenario(0.0, 0.0, 0.0, 0.1, 0.5)
    proc = DisturbanceProcess(dist, wind, np.random.default_rng(3))
    f, tau, gust = [], [], []
    for _ in range(40000):
        proc.step(1e-3)
        f.append(proc.f_ext.copy())
        tau.append(proc.tau_ext.copy())
        gust.append(proc.gust.copy())
    fa, ta, ga = np.array(f), np.array(tau), np.array(gust)
    assert np.all(np.abs(fa) <= 2e-4)
    assert np.abs(fa).max() > 1.5e-4  # it explores its range
    inc = np.diff(ta, axis=0)  # torque walk never reaches its wide bound: pure diffusion
    assert np.std(inc) == pytest.approx(1e-6 * math.sqrt(1e-3), rel=0.03)
    assert np.std(ga) == pytest.approx(0.1, rel=0.15)


def test_scalar_dynamics_equals_robot_model() -> None:
    from plant_emulator.body import ScalarDynamics
    from robot_model.dynamics import dynamics
    from tests.support.emulator import ROBOT

    p = ROBOT.perturbed(1.05, 1.1, 0.97)
    fast = ScalarDynamics(p)
    rng = np.random.default_rng(11)
    for _ in range(200):
        x = rng.standard_normal(13)
        x[6:10] /= np.linalg.norm(x[6:10])
        x[10:13] *= 20.0
        u = np.array([1e-2, 1e-4, -1e-4]) * rng.standard_normal(3)
        fe, te, va = 1e-3 * rng.standard_normal(3), 1e-6 * rng.standard_normal(3), \
            rng.standard_normal(3)
        ref = dynamics(x, u, p, fe, te, va)
        got = fast.deriv(x.tolist(), u.tolist(), fe.tolist(), te.tolist(), va.tolist())
        assert np.allclose(got, ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())
