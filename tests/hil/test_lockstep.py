"""The composed flight core flown in lockstep against the emulator core (virtual clock, seeded).

Every flight uses the nominal scenario (Vicon noise, latency, jitter, drops, duplicates,
reordering and stalls; actuator lag, delay and mapping error; random-walk disturbances), so
the figures are those of a realistic rig, not of an ideal plant. Faults are injected through
the plant's public disturbance state and the harness's delivery filter
(hil.lockstep.run_lockstep(on_tick=..., deliver=...)).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from hil import LockstepResult, Step, make_pair, run_lockstep
from plant_emulator import MocapDelivery, PlantCore, SyncDelivery

HOLD = np.array([0.0, 0.0, 0.10])  # the takeoff reference ends 10 cm above the start


def _tilt_deg(x: np.ndarray) -> float:
    """Angle (deg) between body z and world z of a state (13,)."""
    r33 = 1.0 - 2.0 * (float(x[7]) ** 2 + float(x[8]) ** 2)
    return math.degrees(math.acos(max(-1.0, min(1.0, r33))))


def _fly(steps: list[Step], duration: float, *, seed: int = 1, rate: int | None = None,
         on_tick: Callable[..., None] | None = None,
         deliver: Callable[[MocapDelivery | SyncDelivery], bool] | None = None,
         stop_landed: bool = True) -> LockstepResult:
    core, plant = make_pair("nominal", seed=seed, feedback_rate_hz=rate)
    landed_at: list[float] = []

    def stop(c: object, p: PlantCore) -> bool:
        # run on 0.3 s after LANDED: the amplitudes are zero then and the robot must rest
        if str(core.modes.state) == "LANDED":
            if not landed_at:
                landed_at.append(p.t)
            return p.t >= landed_at[0] + 0.3
        return False

    return run_lockstep(core, plant, steps, duration, on_tick=on_tick, deliver=deliver,
                        stop=stop if stop_landed else None)


def _events(res: LockstepResult) -> list[tuple[str, str]]:
    return [(str(e["event"]), str(e["to"])) for e in res.core.events]


def _landed_upright(res: LockstepResult) -> None:
    assert res.plant.crash is None, res.plant.crash
    assert str(res.core.modes.state) == "LANDED"
    t_landed = float(res.core.events[-1]["t"])
    assert res.core.events[-1]["event"] == "landed"
    # touchdown is declared at most a few mm above the floor, then the robot rests on it
    assert res.x[int(np.searchsorted(res.t, t_landed)), 2] < 0.005
    assert res.x[-1, 2] == 0.0 and res.t[-1] >= t_landed + 0.29
    assert _tilt_deg(res.x[-1]) < 10.0


def _mask(res: LockstepResult, mode: str) -> np.ndarray:
    return np.array([m == mode for m in res.modes()])


# ------------------------------------------------------------------ takeoff, hover, land
@pytest.fixture(scope="module")
def hover_flight() -> LockstepResult:
    """Takeoff, 10 s of HOVER, landing with the geometric controller."""
    steps = [Step(0.5, "arm"), Step(0.6, "takeoff"),
             # the takeoff reference lasts ~1.46 s: land 10 s after HOVER began
             Step(12.1, "land", when_mode="HOVER")]
    return _fly(steps, 16.0)


@pytest.mark.slow
def test_hover_rms_position_error_below_5_mm(hover_flight: LockstepResult) -> None:
    res = hover_flight
    hov = _mask(res, "HOVER")
    assert hov.sum() >= 9900  # >= 9.9 s of hover (1 kHz rows)
    err = res.x[hov, 0:3] - HOLD
    rms = float(np.sqrt(np.mean(np.sum(err ** 2, axis=1))))
    print(f"hover: RMS position error (truth) {1000 * rms:.2f} mm over {hov.sum() / 1000:.1f} s")
    assert rms < 5e-3


@pytest.mark.slow
def test_takeoff_hover_land_lands_upright(hover_flight: LockstepResult) -> None:
    res = hover_flight
    assert _events(res) == [("arm", "ARMED"), ("takeoff", "TAKEOFF"), ("takeoff_done", "HOVER"),
                            ("land", "LANDING"), ("landed", "LANDED")]
    _landed_upright(res)
    # it lands where it took off (lateral drift of the whole flight)
    assert float(np.hypot(*res.x[-1, 0:2])) < 0.01
    assert res.core.counters["mocap_lost"] == 0 and res.core.ukf.counters["reinit_gated"] == 0


@pytest.mark.slow
def test_ukf_velocity_and_rate_errors_in_flight(hover_flight: LockstepResult) -> None:
    """Errors of the estimate handed to the controller (propagated to the tick) against truth.

    Bounds: in this flight the measured RMS is ~1.6 cm/s and ~1.4 rad/s (figures of the
    nominal scenario: 0.2 mm / 0.3 deg Vicon noise at 400 Hz, whose finite differences alone
    carry ~0.1 m/s and ~3 rad/s per frame); the bounds are about twice these, so they catch a
    filter that stops using the dynamics (RMS then rises towards the finite-difference noise)
    or lags (errors then scale with the flight's speeds and rates)."""
    res = hover_flight
    m = np.array(res.modes())
    fl = np.isin(m, ["TAKEOFF", "HOVER", "LANDING"])
    ev = np.linalg.norm(res.column("est_v")[fl] - res.x[fl, 3:6], axis=1)
    ew = np.linalg.norm(res.column("est_omega")[fl] - res.x[fl, 10:13], axis=1)
    ep = np.linalg.norm(res.column("est_p")[fl] - res.x[fl, 0:3], axis=1)
    rms = lambda a: float(np.sqrt(np.mean(a ** 2)))  # noqa: E731
    print(f"UKF in flight ({fl.sum() / 1000:.1f} s): position RMS {1e3 * rms(ep):.2f} mm, "
          f"velocity RMS {100 * rms(ev):.2f} cm/s p99 {100 * np.percentile(ev, 99):.2f} cm/s, "
          f"rate RMS {rms(ew):.2f} rad/s p99 {np.percentile(ew, 99):.2f} rad/s "
          f"({math.degrees(rms(ew)):.0f} deg/s)")
    assert rms(ep) < 1e-3
    assert rms(ev) < 0.035 and float(np.percentile(ev, 99)) < 0.08
    assert rms(ew) < 3.0 and float(np.percentile(ew, 99)) < 6.0


# ------------------------------------------------------------------ external torque
TAU_STEP = np.array([1.0e-5, -0.7e-5, 0.0])  # N m: ~10% of the hover torque authority, 3x
# the nominal scenario's random-walk bound (3.5e-6 N m)


def test_constant_torque_is_estimated_within_20_percent_after_1_s() -> None:
    t_inj = 2.5

    def inject(now: float, core: object, plant: PlantCore) -> None:
        if now >= t_inj:  # a constant torque replaces the random walk
            d = plant.disturbance
            d.t_sigma = np.zeros(3)
            d.t_max = np.full(3, 1.0)
            d.tau_ext = TAU_STEP.copy()

    res = _fly([Step(0.5, "arm"), Step(0.6, "takeoff")], t_inj + 1.5, on_tick=inject)
    te = res.column("est_tau_ext")
    later = res.t >= t_inj + 1.0
    err = np.linalg.norm(te[later] - TAU_STEP, axis=1) / np.linalg.norm(TAU_STEP)
    print(f"tau_ext 1 s after the step: {te[later][0]} N m (true {TAU_STEP}); "
          f"relative error max {err.max():.1%} over the next 0.5 s")
    assert err.max() <= 0.2
    before = (res.t > t_inj - 0.5) & (res.t < t_inj)
    assert np.linalg.norm(te[before] - TAU_STEP, axis=1).min() > 0.5 * np.linalg.norm(TAU_STEP)
    assert res.plant.crash is None and str(res.core.modes.state) == "HOVER"


# ------------------------------------------------------------------ tumble
def test_recovers_from_a_1000_dps_tumble_and_lands_on_its_feet() -> None:
    """A torque impulse over one 1 ms physics step sets omega_x to 1000 deg/s mid-hover; an
    abort 10 ms later hands over to the fallback (RECOVERY), which lands by itself."""
    t_inj = 2.8
    j_xx = None

    def tumble(now: float, core: object, plant: PlantCore) -> None:
        nonlocal j_xx
        d = plant.disturbance
        if abs(now - t_inj) < 1e-9:
            j_xx = float(plant.params.inertia[0])
            d.t_max = np.full(3, 1.0)
            d.tau_ext = np.array([j_xx * math.radians(1000.0) / plant.h, 0.0, 0.0])
        elif abs(now - t_inj - plant.h) < 1e-9:
            d.tau_ext = np.zeros(3)
            d.t_max = np.asarray(plant.scenario.disturbance.torque_max, dtype=float)

    res = _fly([Step(0.5, "arm"), Step(0.6, "takeoff"), Step(t_inj + 0.01, "abort")], 8.0,
               on_tick=tumble)
    after = res.t > t_inj
    w_max = math.degrees(float(np.max(np.linalg.norm(res.x[after, 10:12], axis=1))))
    i0 = int(np.searchsorted(res.t, t_inj + 0.002))
    print(f"tumble: |omega_xy| {math.degrees(np.linalg.norm(res.x[i0, 10:12])):.0f} deg/s "
          f"after the impulse, max {w_max:.0f} deg/s; events {_events(res)}")
    assert math.degrees(abs(res.x[i0, 10])) >= 950.0  # the impulse did what it should
    ev = _events(res)
    assert ev[-3:] == [("abort", "RECOVERY"), ("recovered", "LANDING"), ("landed", "LANDED")]
    # upright and damped 0.3 s after the tumble, well before touchdown
    k = int(np.searchsorted(res.t, t_inj + 0.3))
    assert _tilt_deg(res.x[k]) < 20.0
    assert math.degrees(float(np.linalg.norm(res.x[k, 10:12]))) < 200.0
    assert res.x[k, 2] > 0.02
    _landed_upright(res)


# ------------------------------------------------------------------ mocap gap
def test_survives_a_200_ms_mocap_gap() -> None:
    t_gap = 3.0

    def deliver(d: MocapDelivery | SyncDelivery) -> bool:
        return not (isinstance(d, MocapDelivery) and t_gap <= d.deliver_at < t_gap + 0.2)

    res = _fly([Step(0.5, "arm"), Step(0.6, "takeoff")], 7.0, deliver=deliver)
    modes = res.modes()
    assert "KILLED" not in modes
    ev = _events(res)
    print(f"mocap gap: events {ev}")
    # the coasting estimate carries the fallback: RECOVERY, then a landing on its own
    assert ("mocap_lost", "RECOVERY") in ev and ev[-1] == ("landed", "LANDED")
    gap = (res.t >= t_gap) & (res.t < t_gap + 0.25)
    lat = np.linalg.norm(res.x[gap, 0:2] - HOLD[0:2], axis=1)
    est_err = np.linalg.norm(res.column("est_p") - res.x[:, 0:3], axis=1)
    print(f"mocap gap: lateral error max {1e3 * lat.max():.1f} mm, estimate error max "
          f"{1e3 * est_err[gap].max():.1f} mm in the gap")
    assert lat.max() < 0.03
    assert est_err[gap].max() < 0.03
    back = (res.t >= t_gap + 0.25) & (res.t < t_gap + 1.0)  # 50 ms after the feed returned
    assert est_err[back].max() < 2e-3
    _landed_upright(res)


# ------------------------------------------------------------------ baseline trajectory
def test_baseline_flies_the_saccade_and_lands_at_its_start() -> None:
    core_steps = [Step(0.5, "arm"), Step(1.0, "fly", {"name": "saccade",
                                                       "controller": "baseline"})]
    res = _fly(core_steps, 1.0 + 4.9 + 3.0)
    ev = _events(res)
    assert ev == [("arm", "ARMED"), ("fly", "TRACKING(saccade)"), ("landed", "LANDED")]
    ref = res.core.references["saccade"]
    tr = _mask(res, "TRACKING(saccade)")
    t0 = float(res.t[np.flatnonzero(tr)[0]])
    x_ref = np.array([ref.x[min(round((t - t0) / ref.dt), len(ref.t) - 1), 0:3]
                      for t in res.t[tr]])
    err = np.linalg.norm(res.x[tr, 0:3] - x_ref, axis=1)
    span = float(np.ptp(ref.x[:, 0])) + float(np.ptp(ref.x[:, 2]))
    print(f"saccade (baseline): RMS error {100 * np.sqrt(np.mean(err ** 2)):.2f} cm, "
          f"max {100 * err.max():.2f} cm, reference span {100 * span:.0f} cm")
    assert span > 0.1  # the reference does move
    assert float(np.sqrt(np.mean(err ** 2))) < 0.01
    assert float(np.linalg.norm(res.x[-1, 0:3] - ref.x[0, 0:3])) < 0.01
    _landed_upright(res)


# ------------------------------------------------------------------ feedback rates
@pytest.mark.slow
@pytest.mark.parametrize("rate", [500, 330, 200, 100, 50])
def test_hover_is_stable_at_lower_feedback_rates(rate: int) -> None:
    """The controller at `rate` Hz (zero-order hold), the UKF at 1 kHz: 1.5 s of hover."""
    res = _fly([Step(0.5, "arm"), Step(0.6, "takeoff")], 3.6, rate=rate)
    assert res.core.rate.rate_hz == rate
    hov = _mask(res, "HOVER")
    assert hov.sum() >= 1400
    err = np.linalg.norm(res.x[hov, 0:3] - HOLD, axis=1)
    w = np.degrees(np.linalg.norm(res.x[hov, 10:12], axis=1))
    print(f"{rate} Hz: hover RMS {1e3 * np.sqrt(np.mean(err ** 2)):.2f} mm, "
          f"max {1e3 * err.max():.2f} mm, max rate {w.max():.0f} deg/s")
    assert res.plant.crash is None
    assert float(np.sqrt(np.mean(err ** 2))) < 0.01
    assert err.max() < 0.02


# ------------------------------------------------------------------ unmodelled motion
def test_estimator_follows_a_sudden_large_torque_instead_of_gating_it() -> None:
    """A torque step of ~21% of the hover authority (a tether snag): the UKF gates the first
    poses, widens its covariance and follows; the hover survives within a few cm."""
    t_inj = 2.5
    step = np.array([2.5e-5, -1.75e-5, 0.0])

    def inject(now: float, core: object, plant: PlantCore) -> None:
        if now >= t_inj:
            d = plant.disturbance
            d.t_sigma = np.zeros(3)
            d.t_max = np.full(3, 1.0)
            d.tau_ext = step.copy()

    res = _fly([Step(0.5, "arm"), Step(0.6, "takeoff")], t_inj + 2.0, on_tick=inject)
    after = res.t > t_inj
    dev = float(np.max(np.linalg.norm(res.x[after, 0:3] - HOLD, axis=1)))
    te = res.column("est_tau_ext")[-1]
    c = res.core.ukf.counters
    print(f"torque step {step}: max deviation {100 * dev:.2f} cm, tau_ext {te}, counters "
          f"gated={c['gated']} inflated={c['inflated']} reinit={c['reinit_gated']}")
    assert res.plant.crash is None and str(res.core.modes.state) == "HOVER"
    assert dev < 0.03
    assert c["reinit_gated"] == 0
    assert np.linalg.norm(te - step) < 0.2 * np.linalg.norm(step)
