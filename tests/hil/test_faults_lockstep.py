"""Each fault of docs/operations.md, flown in lockstep (virtual clock, seeded, no sockets).

The same flights as tests/system/test_faults_realtime.py (a saccade flown by the baseline, the
fault injected through the plant's fault schedule 2.1 s after `fly`, inside the maneuver
segment 2.07-2.54 s), with the shipped watchdog timeouts (configs/emulator.toml): the server
core and the plant core are the modules the real processes run, so what these flights show
about the mode logic, the estimator, the frame clock and the phase lock holds for the
processes; what only the processes can show (scheduling, sockets, signals, the control-port
flood) is flown on loopback by `make test-realtime` on a quiet host. The plant runs the nominal
scenario (Vicon noise, latency, jitter, drops, stalls; actuator lag and mapping error;
disturbances).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import pytest

from hil import LockstepResult, Step, make_pair, run_lockstep
from plant_emulator import Fault, PlantCore, fault_from_dict
from protocol import REPO, load_reference
from tests.support.faultcases import BENIGN, IMPULSE, NN_IMPULSE_GAIN, T_FAULT, inverted_time

T_FLY = 1.0  # s: the fly request (armed at 0.5 s)
SACCADE = load_reference(REPO / "references" / "saccade.npz")
FLIP = load_reference(REPO / "references" / "flip.npz")
SEED = 3
WATCHDOG = 0.05 + 0.1  # emulator DAC watchdog timeout + ramp (configs/scenarios/nominal.toml)

pytestmark = pytest.mark.slow


def _tilt_deg(x: np.ndarray) -> float:
    """Angle (deg) between body z and world z of a state (13,)."""
    r33 = 1.0 - 2.0 * (float(x[7]) ** 2 + float(x[8]) ** 2)
    return math.degrees(math.acos(max(-1.0, min(1.0, r33))))


class Flown:
    """One lockstep flight with a fault schedule, and what the tests read from it."""

    def __init__(self, faults: Sequence[dict[str, Any] | Fault], *, name: str = "saccade",
                 controller: str = "baseline", scenario: str = "nominal",
                 settle: float = 3.0, seed: int = SEED) -> None:
        ref = SACCADE if name == "saccade" else FLIP
        core, plant = make_pair(scenario, seed=seed)
        todo = [f if isinstance(f, Fault) else fault_from_dict(dict(f), "test.fault")
                for f in faults]
        self.status: dict[float, dict[str, Any]] = {}
        self.landed_at: float | None = None
        plant_amps: list[np.ndarray] = []

        def on_tick(now: float, c: Any, p: PlantCore) -> None:
            if todo and now >= T_FLY:  # the fault's `at` counts from the fly request
                for f in todo:
                    p.inject(f, T_FLY)
                todo.clear()
            if abs(now - T_FLY + 0.1) < 5e-4:
                self.status[now] = c.status(now)
            plant_amps.append(np.array(p.amplitudes))

        def stop(c: Any, p: PlantCore) -> bool:
            st = str(c.modes.state)
            if st in ("LANDED", "KILLED"):
                if self.landed_at is None:
                    self.landed_at = p.t
                return p.t >= self.landed_at + 0.5
            return False

        steps = [Step(0.5, "arm"), Step(T_FLY, "fly", {"name": name, "controller": controller})]
        self.res: LockstepResult = run_lockstep(core, plant, steps,
                                                T_FLY + ref.duration + settle,
                                                on_tick=on_tick, stop=stop)
        self.ref = ref
        self.plant_amps = np.array(plant_amps)  # (ticks, 4) V applied by the plant's DAC
        self.after = core.status(float(self.res.t[-1]))
        self.before = next(iter(self.status.values()))

    @property
    def modes(self) -> list[str]:
        out: list[str] = []
        for m in self.res.modes():
            b = m.split("(")[0]
            if b in ("ARMED", "IDLE"):
                continue
            if not out or out[-1] != b:
                out.append(b)
        return out

    def t_mode(self, mode: str) -> float:
        """Virtual time (s) of the first tick in `mode`."""
        for t, m in zip(self.res.t, self.res.modes(), strict=True):
            if m.split("(")[0] == mode:
                return float(t)
        raise AssertionError(f"never in {mode}: {self.modes}")

    def why(self, mode: str) -> str:
        for e in self.res.core.events:
            if str(e["to"]).startswith(mode):
                return str(e.get("why", e.get("event")))
        raise AssertionError(f"no event to {mode}")

    def rms_cm(self) -> float:
        """RMS position error (cm) against the reference over the tracking window."""
        tr = np.array([m.startswith("TRACKING") for m in self.res.modes()])
        idx = np.flatnonzero(tr)
        t0 = float(self.res.t[idx[0]])
        k = np.minimum(np.rint((self.res.t[idx] - t0) / self.ref.dt).astype(int),
                       len(self.ref.t) - 1)
        err = np.linalg.norm(self.res.x[idx, 0:3] - self.ref.x[k, 0:3], axis=1)
        return 100.0 * float(np.sqrt(np.mean(err ** 2)))

    def column(self, key: str) -> np.ndarray:
        return self.res.column(key)

    def landed_upright(self) -> None:
        assert self.res.plant.crash is None, self.res.plant.crash
        assert self.modes[-1] == "LANDED", self.modes
        assert self.res.x[-1, 2] == 0.0 and _tilt_deg(self.res.x[-1]) < 10.0

    def undriven_after(self, t: float, plant_delay: float = 0.005) -> None:
        """No amplitude commanded by the server after t (s), none applied by the plant's DAC
        after t + plant_delay (s)."""
        later = self.res.t > t
        assert later.sum() > 100
        assert np.all(self.column("amps")[later] == 0.0)
        later = self.res.t > t + plant_delay
        assert later.sum() > 100
        assert np.all(self.plant_amps[later] == 0.0)


@pytest.fixture(scope="module")
def clean() -> Flown:
    return Flown([])


def test_clean_saccade(clean: Flown) -> None:
    assert clean.modes == ["TRACKING", "LANDED"], clean.modes
    print(f"clean saccade: RMS {clean.rms_cm():.2f} cm")
    assert clean.rms_cm() < 3.0
    clean.landed_upright()


# --------------------------------------------------------------------------- mocap: coasted

@pytest.mark.parametrize("case", sorted(BENIGN))
def test_mocap_fault_is_coasted(clean: Flown, case: str) -> None:
    """Short mocap faults: the UKF coasts, no mode change, the flight keeps its accuracy
    (within 1 cm RMS of the clean flight, as docs/operations.md promises)."""
    f = Flown(BENIGN[case])
    print(f"{case}: RMS {f.rms_cm():.2f} cm (clean {clean.rms_cm():.2f})")
    assert f.modes == ["TRACKING", "LANDED"], f.modes
    assert f.rms_cm() < clean.rms_cm() + 1.0
    f.landed_upright()
    t = f.res.t
    age = f.column("mocap_age")[(t >= T_FLY) & (t <= T_FLY + SACCADE.duration)]
    assert np.nanmax(age) < 0.1  # never reached the mocap timeout
    m0, m1 = f.before["mocap"], f.after["mocap"]
    if case == "outage_50ms":
        assert np.nanmax(age) > 0.045  # the outage happened
    if case == "loss_bursts":
        assert m1["gaps"] - m0["gaps"] > 50
    if case == "delay_spike_20ms":  # the spike happened and its frames were restamped
        assert m1["frame_clock"]["late"] > m0["frame_clock"]["late"]
        assert m1["frame_clock"]["max_lateness_ms"] > 15.0
    if case == "storm":
        assert m1["duplicates"] - m0["duplicates"] > 500
        assert m1["out_of_order"] > m0["out_of_order"]
        assert f.res.core.mocap.counters.get("other_bodies", 0) > 100


# --------------------------------------------------------------------------- mocap: watchdogs


def test_mocap_outage_500ms_in_the_fastest_part_recovers_then_lands() -> None:
    """500 ms without poses in the fastest part of the saccade: RECOVERY at 100 ms on the
    coasting estimate, upright and damped (LANDING), the poses come back and it lands. On
    this seed and rig; docs/operations.md: at 1 m/s the robot may also leave the geofence
    blind and be killed (seen through the real processes)."""
    f = Flown([{"kind": "mocap_outage", "at": T_FAULT, "duration": 0.5}])
    print(f"outage 500 ms: modes {f.modes}, events "
          f"{[(e['event'], e['to']) for e in f.res.core.events]}")
    assert f.modes == ["TRACKING", "RECOVERY", "LANDING", "LANDED"], f.modes
    t_rec = f.t_mode("RECOVERY") - (T_FLY + T_FAULT)
    assert 0.099 < t_rec < 0.11, t_rec  # mocap_timeout 100 ms
    f.landed_upright()


def test_mocap_outage_400ms_in_hover_lands_without_turning_over() -> None:
    """400 ms without poses in the saccade's hover (1.5 s after `fly`): RECOVERY at 100 ms,
    upright, so LANDING on the coasting estimate; when the filter gives up its coast (300 ms)
    the core descends blind, and the poses come back and it lands. The robot's attitude drifts
    unseen while coasting (to 23-59 deg over seeds 0-5); it must not be driven further. Before
    the blind descent started at the filter's give-up, the landing controller chased the lost
    filter's zero estimate for 200 ms and turned the robot past 100 deg on seeds 0-5 (161 deg
    and a geofence exit on this seed)."""
    t_out = 1.5
    f = Flown([{"kind": "mocap_outage", "at": t_out, "duration": 0.4}])
    ev = [(e["event"], str(e["to"])) for e in f.res.core.events]
    print(f"outage 400 ms in hover: modes {f.modes}, events {ev}")
    assert f.modes == ["TRACKING", "LANDING", "LANDED"], f.modes
    assert ev == [("arm", "ARMED"), ("fly", "TRACKING(saccade)"), ("mocap_lost", "RECOVERY"),
                  ("recovered", "LANDING"), ("landed", "LANDED")], ev  # no geofence exit
    t = f.res.t
    w = (t > T_FLY + t_out) & (t < T_FLY + t_out + 0.8)
    tilt = max(_tilt_deg(x) for x in f.res.x[w])
    assert tilt < 90.0, tilt
    blind = (t > T_FLY + t_out + 0.31) & (t < T_FLY + t_out + 0.39)
    w_blind = 0.85 * f.res.core.robot.weight
    assert np.allclose(f.column("u")[blind], [w_blind, 0.0, 0.0])
    f.landed_upright()


def test_mocap_lost_for_good_ends_killed_and_undriven() -> None:
    f = Flown([{"kind": "mocap_outage", "at": T_FAULT, "duration": math.inf}])
    assert f.modes[:2] == ["TRACKING", "RECOVERY"] and f.modes[-1] == "KILLED", f.modes
    t_kill = f.t_mode("KILLED") - (T_FLY + T_FAULT)
    assert 1.99 < t_kill < 2.02, t_kill  # mocap_kill_after 2 s
    f.undriven_after(f.t_mode("KILLED"))  # FLAG_KILL zeroes at its arrival (next tick)


# --------------------------------------------------------------------------- DAC


def test_dac_sync_lost_kills_with_zero_amplitudes() -> None:
    f = Flown([{"kind": "dac_sync_lost", "at": T_FAULT, "duration": math.inf}])
    assert f.modes == ["TRACKING", "KILLED"], f.modes
    t_kill = f.t_mode("KILLED") - (T_FLY + T_FAULT)
    # lost_timeout 50 ms after the last sync, which came at most one DAC cycle before
    assert 0.05 - 1.0 / 330.0 - 1e-3 < t_kill < 0.05 + 2e-3, t_kill
    # no sync, no schedule: the server sends nothing, and the DAC watchdog ramps down
    f.undriven_after(f.t_mode("KILLED"), plant_delay=WATCHDOG + 0.005)


def test_dac_drift_100ppm_phase_lock_holds() -> None:
    """The DAC crystal 100 ppm fast: the phase lock follows it, every cycle of the flight
    gets a fresh command in time (none missed, none late), no relock."""
    f = Flown([], scenario="dac_drift_100ppm")
    d0, d1 = f.before["dac"], f.after["dac"]
    print(f"drift 100 ppm: fitted {d1['drift_ppm']} ppm, applied {d1['applied']}, "
          f"late {d1['late']}, missed {d1['missed']}, relocks {d1['relocks']}")
    assert f.modes == ["TRACKING", "LANDED"], f.modes
    assert d1["locked"] and not d1["lost"] and d1["relocks"] == d0["relocks"]
    assert 50.0 < d1["drift_ppm"] < 150.0
    applied = d1["applied"] - d0["applied"]
    assert applied > 330 * (SACCADE.duration - 0.2)
    assert d1["missed"] - d0["missed"] == 0
    assert d1["late"] - d0["late"] == 0
    f.landed_upright()


def test_emulator_restart_in_place_mid_flight_relocks_and_lands() -> None:
    """The DAC restarts (new epoch, cycle count from 0) while flying, as on SIGHUP: the phase
    lock detects it and relocks, and the core hands over to the fallback, which lands."""
    f = Flown([Fault("emulator_restart", at=T_FAULT, name="sighup")])
    assert f.modes == ["TRACKING", "RECOVERY", "LANDING", "LANDED"], f.modes
    assert "DAC restarted" in f.why("RECOVERY")
    assert f.after["dac"]["relocks"] == f.before["dac"]["relocks"] + 1
    assert f.after["dac"]["locked"]
    f.landed_upright()


def test_emulator_restart_soon_after_start_keeps_mocap() -> None:
    """A restart 1 s into the flight, 2 s into the emulator's stream: the new Vicon frame
    numbers are only ~800 behind the newest, within the reordering window, yet the stream is
    re-synchronised on them and the fallback lands on mocap (no mocap loss). A robot flying
    calmly when the restart is seen is recovered within the tick of the abort, so RECOVERY
    may not last a whole tick: the core's events show it."""
    f = Flown([Fault("emulator_restart", at=1.0, name="sighup")])
    assert f.modes in (["TRACKING", "RECOVERY", "LANDING", "LANDED"],
                       ["TRACKING", "LANDING", "LANDED"]), f.modes
    assert "DAC restarted" in f.why("RECOVERY")
    assert f.why("LANDING") == "upright and rates damped"
    assert f.after["counters"]["dac_restarts"] == f.before["counters"]["dac_restarts"] + 1
    assert f.after["mocap"]["resyncs"] == f.before["mocap"]["resyncs"] + 1
    assert f.after["mocap"]["age_ms"] < 10.0
    f.landed_upright()


# --------------------------------------------------------------------------- flip


def test_flip_impulse_baseline_lands_upright() -> None:
    """The jerk of fault_flip_impulse while inverted; the baseline (no tube check)."""
    t_inv = inverted_time(FLIP)
    f = Flown([{**IMPULSE, "at": t_inv - 0.02}], name="flip")
    assert f.modes[-1] == "LANDED", f.modes
    f.landed_upright()


@pytest.mark.skipif(not (REPO / "policies" / "flip.npz").exists(),
                    reason="policies/flip.npz not trained yet (rtmpc train flip)")
def test_flip_impulse_nn_tube_exit_falls_back_and_lands() -> None:
    """The policy flies the flip inside its tube up to the impulse; the impulse throws the
    robot out of the tube, the fallback takes over and lands it upright."""
    t_inv = inverted_time(FLIP)
    clean_nn = Flown([], name="flip", controller="nn")
    assert clean_nn.modes == ["TRACKING", "LANDED"], clean_nn.modes
    jerk = {**IMPULSE, "at": t_inv - 0.02,
            "force": [NN_IMPULSE_GAIN * f for f in IMPULSE["force"]],
            "torque": [NN_IMPULSE_GAIN * m for m in IMPULSE["torque"]]}
    f = Flown([jerk], name="flip", controller="nn", settle=8.0)
    print("nn flip with impulse:", [(e["t"], e["event"], e["to"]) for e in f.res.core.events])
    assert f.modes[:2] == ["TRACKING", "RECOVERY"] and f.modes[-1] == "LANDED", f.modes
    assert f.after["counters"]["fallback_engaged"] > f.before["counters"]["fallback_engaged"]
    t_exit = f.t_mode("RECOVERY") - T_FLY
    assert t_exit >= t_inv - 0.02, f"tube exit at t = {t_exit:.3f} s, before the impulse"
    f.landed_upright()
