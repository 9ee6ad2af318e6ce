"""rtmpc identify: the fit on a short synthetic log with known parameters, the scenario and
intervals it writes, and that it reads no truth (emulator scenarios, truth logs).

The synthetic log is made backwards from a smooth flight: the poses give the wrench the body
needed (robot_model's equations with a known mass, inertia and steady force), the wrench the
true lifts (unit-force allocation), the known calibration errors the calibrated lifts, the
known Butterworth and delay the lifts latched at each DAC cycle (the filter inverted on the
smooth signal, the cycle's hold centred on it), and the calibration the amplitudes. Poses
arrive a known latency after capture.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import pytest

from protocol import DAC_TOPIC, FLAG_ENABLE, MOCAP_TOPIC, REPO, FlightLogWriter
from robot_model import load_actuators, load_robot_params, quat_to_rotmat, unit_force_matrix
from rtmpc.commands import identify as identify_cmd
from rtmpc.identify import NAMES, fit, load_flight
from tests.support.opens import record_opens

ROBOT = load_robot_params(REPO / "configs" / "robot.toml")
BANK, _ = load_actuators(REPO / "configs" / "actuators.toml")
TRUE = {"mapping_error": np.array([0.04, -0.03, 0.06, -0.02]), "inertia_scale": 1.08,
        "cutoff_hz": 90.0, "delay": 0.0025, "latency": 0.0035}
F_EXT = np.array([1.0e-4, -0.5e-4, -1.5e-4])  # N, world
CYCLE = 1.0 / 330.0


def _quat_from_z(z: np.ndarray) -> np.ndarray:
    """(N, 4) unit quaternions turning e3 onto the unit vectors z (N, 3), yaw-free."""
    w = np.sqrt((1.0 + z[:, 2]) / 2.0)
    return np.stack([w, -z[:, 1] / (2 * w), z[:, 0] / (2 * w), np.zeros(len(z))], axis=1)


def synthetic_log(path: Path, seconds: float = 8.0, rate_hz: float = 400.0) -> Path:
    """A server flight log (/mocap, /dac) of a smooth 8 s flight with the TRUE parameters."""
    dt = 1e-4
    t = np.arange(0.0, seconds, dt)
    w = 2 * np.pi * np.array([[0.7, 1.1, 1.9], [1.3, 0.5, 2.3], [0.9, 1.7, 2.9]])
    amp = np.array([[0.03, 0.01, 0.005], [0.025, 0.015, 0.004], [0.02, 0.01, 0.006]])
    p = np.zeros((t.size, 3))
    for j in range(3):
        for k in range(3):
            p[:, j] += amp[j, k] * np.sin(w[j, k] * t + k)
    p[:, 2] += 0.2
    v = np.gradient(p, dt, axis=0)
    a = np.gradient(v, dt, axis=0)
    m = ROBOT.mass
    thrust_w = m * (a + np.array([0.0, 0.0, ROBOT.gravity])) + ROBOT.drag_translational * v \
        - F_EXT
    thrust = np.linalg.norm(thrust_w, axis=1)
    q = _quat_from_z(thrust_w / thrust[:, None])
    qd = np.gradient(q, dt, axis=0)
    qw, qx, qy, qz = q.T
    om = np.stack([2 * (qw * qd[:, 1] - qx * qd[:, 0] - qy * qd[:, 3] + qz * qd[:, 2]),
                   2 * (qw * qd[:, 2] + qx * qd[:, 3] - qy * qd[:, 0] - qz * qd[:, 1]),
                   2 * (qw * qd[:, 3] - qx * qd[:, 2] + qy * qd[:, 1] - qz * qd[:, 0])], axis=1)
    inertia = np.asarray(ROBOT.inertia) * TRUE["inertia_scale"]
    tau = inertia * np.gradient(om, dt, axis=0) + np.cross(om, om * inertia) \
        + ROBOT.drag_rotational * om * np.abs(om)
    forces = np.c_[thrust, tau[:, 0:2]] @ unit_force_matrix(ROBOT.arm_x, ROBOT.arm_y).T
    cal = forces / (1.0 + TRUE["mapping_error"])
    wc = 2 * np.pi * TRUE["cutoff_hz"]
    d1 = np.gradient(cal, dt, axis=0)
    sat = cal + math.sqrt(2.0) / wc * d1 + np.gradient(d1, dt, axis=0) / wc ** 2
    writer = FlightLogWriter(path, threaded=False, epoch_offset=1.7e9)
    t_cycles = np.arange(0.3, seconds - 0.1, CYCLE)
    for k, tc in enumerate(t_cycles):
        # the lift this cycle holds: the needed input at the middle of its hold, t_d later
        f = np.array([np.interp(tc + CYCLE / 2 + TRUE["delay"], t, sat[:, i]) for i in range(4)])
        amps = BANK.voltages(f)
        writer.log_message(DAC_TOPIC, tc - 1e-3, {
            "t": tc - 1e-3, "seq": k, "cycle": k, "t_cycle": tc, "amps": amps.tolist(),
            "flags": FLAG_ENABLE, "wrench": [0.0, 0.0, 0.0], "wrench_cal": [0.0, 0.0, 0.0]})
    for n, tcap in enumerate(np.arange(0.5, seconds - 0.2, 1.0 / rate_hz)):
        i = round(tcap / dt)
        arrival = tcap + TRUE["latency"]
        writer.log_message(MOCAP_TOPIC, arrival, {
            "t": arrival, "t_stamp": arrival, "frame": 5000 + n, "gap": 0,
            "p": p[i].tolist(), "q": q[i].tolist(), "body": "robot"})
        writer.log_tick(arrival, {"t": arrival, "mode": "HOVER", "t_traj": -1.0})
        writer.pump()
    writer.close()
    return path


def _identify_args(log: Path, out: Path) -> argparse.Namespace:
    """`rtmpc identify LOG --out OUT` with the shipped configuration."""
    return argparse.Namespace(
        logs=[log], out=out, mass=None, robot_config=REPO / "configs" / "robot.toml",
        actuators_config=REPO / "configs" / "actuators.toml",
        estimator_config=REPO / "configs" / "estimator.toml", references=REPO / "references",
        accept_wide=False)


@pytest.fixture(scope="module")
def log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return synthetic_log(tmp_path_factory.mktemp("identify") / "flight.mcap")


def test_the_synthetic_flight_is_consistent(log: Path) -> None:
    """The poses are upright enough and the amplitudes inside the calibration's range."""
    fd = load_flight(log)
    assert len(fd.runs) == 1 and fd.period == pytest.approx(1 / 400, rel=1e-6)
    assert np.all(fd.amps > 600.0) and np.all(fd.amps < BANK.v_max)
    tilt = np.degrees(np.arccos(quat_to_rotmat(fd.runs[0].q)[:, 2, 2]))
    assert 3.0 < tilt.max() < 30.0


def test_fit_recovers_the_known_parameters(log: Path) -> None:
    r = fit([load_flight(log)], ROBOT, BANK)
    v = r.values
    np.testing.assert_allclose([v[f"mapping_error_{i}"] for i in range(1, 5)],
                               TRUE["mapping_error"], atol=0.01)
    assert v["inertia_scale"] == pytest.approx(TRUE["inertia_scale"], rel=0.03)
    assert v["total_delay_ms"] == pytest.approx(1e3 * (TRUE["delay"] + TRUE["latency"]),
                                                abs=0.3)
    assert v["cutoff_hz"] == pytest.approx(TRUE["cutoff_hz"], rel=0.2)
    np.testing.assert_allclose(r.f_ext, F_EXT, atol=3e-5)
    assert set(r.ci95) == set(NAMES) and r.ci95["mass_scale"] == 0.0
    assert all(math.isfinite(x) and x >= 0.0 for x in r.ci95.values())
    assert r.rms["accel_ms2"] < 0.05


def test_identify_writes_a_scenario_and_reads_no_truth(log: Path, tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    """Every file identify opens is a log or the lab's configuration: no emulator scenario,
    no truth log (a truth file planted next to the log is never opened)."""
    (log.parent / "truth.mcap").write_bytes(b"not to be read")
    opened = record_opens(monkeypatch)
    out = tmp_path / "rig.toml"
    ns = _identify_args(log, out)
    assert identify_cmd.run(ns) == 0
    monkeypatch.undo()
    scenarios = str(REPO / "configs" / "scenarios")
    assert opened and not [p for p in opened if p.startswith(scenarios) or "truth" in p]
    assert str(log) in opened
    from plant_emulator import load_scenario

    sc = load_scenario(out)  # extends nominal: a scenario the emulator flies
    assert 'extends = "nominal"' in out.read_text().splitlines()  # by name, wherever written
    got = json.loads(out.with_suffix(".json").read_text())
    assert sc.plant.inertia_scale == pytest.approx(got["values"]["inertia_scale"], rel=1e-5)
    np.testing.assert_allclose(sc.actuator.mapping_error, TRUE["mapping_error"], atol=0.01)
    assert sc.vicon.latency == 0.003  # the lab's measured latency takes its share
    # the rig's lag (delay, latency, the filter's low-frequency lag) is the fitted one
    from rtmpc.identify.report import butterworth_lag as lag
    assert sc.actuator.delay + 0.003 + lag(sc.actuator.cutoff_hz) == pytest.approx(
        got["values"]["total_delay_ms"] * 1e-3 + lag(got["values"]["cutoff_hz"]), abs=1e-8)
    assert set(got["ci95"]) == set(NAMES) and "mass_scale" in got["not_identifiable"]


def test_a_cutoff_the_flight_cannot_pin_is_written_as_assumed_with_its_lag_in_the_delay(
        log: Path) -> None:
    """A cutoff interval wider than half its value: the rig keeps the assumed cutoff, and the
    fitted filter's low-frequency lag beyond it moves into the delay (the total lag stays)."""
    import dataclasses

    from rtmpc.identify import report

    r = fit([load_flight(log)], ROBOT, BANK)
    # the synthetic flight pins the total lag, not how it splits into filter and delay
    assert r.ci95["cutoff_hz"] > r.values["cutoff_hz"] and not report.cutoff_identified(r)
    tight = dataclasses.replace(r, values={**r.values, "cutoff_hz": 80.0},
                                ci95={**r.ci95, "cutoff_hz": 10.0})
    assert report.cutoff_identified(tight)
    v = report.rig_values(tight, ROBOT, 0.003)
    assert v["actuator"]["cutoff_hz"] == 80.0
    assert v["actuator"]["delay"] == pytest.approx(r.values["total_delay_ms"] * 1e-3 - 0.003)
    loose = dataclasses.replace(r, values={**r.values, "cutoff_hz": 55.0},
                                ci95={**r.ci95, "cutoff_hz": 162.0})
    assert not report.cutoff_identified(loose)
    w = report.rig_values(loose, ROBOT, 0.003)
    assert w["actuator"]["cutoff_hz"] == report.ASSUMED_CUTOFF_HZ == 100.0
    lag = report.butterworth_lag
    total = loose.values["total_delay_ms"] * 1e-3
    assert w["actuator"]["delay"] + 0.003 + lag(100.0) == pytest.approx(total + lag(55.0))
    text = report.scenario_toml(loose, ROBOT, 0.003, "loose", ["x.mcap"])
    assert "cutoff_hz = 100   # assumed: not identified (55 +-162 Hz)" in text


def test_a_slow_rig_gets_the_server_prediction_a_nominal_one_does_not(log: Path) -> None:
    """server_core: an identified actuator lag 3 ms or more beyond nominal's asks the server
    to predict over the excess (and tell the UKF the commands act that much later); the
    synthetic flight's nominal-like delay asks for nothing, in the TOML and the JSON."""
    import dataclasses

    from plant_emulator import load_scenario
    from rtmpc.identify import companion, report, scenario_toml, server_core, server_core_for

    assert report.NOMINAL_ACTUATOR_DELAY == load_scenario("nominal").actuator.delay
    from flight_server.core import CoreConfig
    assert report.NOMINAL_ACTUATION_DELAY == CoreConfig().actuation_delay
    assert server_core_for(0.0025) == {} and server_core_for(0.0054) == {}
    assert server_core_for(0.0056) == {"actuation_delay_ms": 6.1, "predict_ahead_ms": 3.1}
    assert server_core_for(0.0133) == {"actuation_delay_ms": 13.8, "predict_ahead_ms": 10.8}
    # a slower filter is lag too: 50 Hz adds 2.25 ms to nominal's 100 Hz
    assert server_core_for(0.0025, 50.0) == {}
    assert server_core_for(0.0040, 50.0) == {"actuation_delay_ms": 6.8, "predict_ahead_ms": 3.8}
    r = fit([load_flight(log)], ROBOT, BANK)
    assert server_core(r, ROBOT, 0.003) == {}
    assert "predict_ahead_ms" not in scenario_toml(r, ROBOT, 0.003, "rig", ["x.mcap"])
    slow = dataclasses.replace(r, values={**r.values, "total_delay_ms":
                                          r.values["total_delay_ms"] + 10.0})
    keys = server_core(slow, ROBOT, 0.003)
    act = report.rig_values(slow, ROBOT, 0.003)["actuator"]
    lag = report.butterworth_lag
    excess = act["delay"] + lag(act["cutoff_hz"]) - 0.0025 - lag(100.0)
    assert keys["predict_ahead_ms"] == pytest.approx(1e3 * excess, abs=0.05)
    assert keys["actuation_delay_ms"] == pytest.approx(3.0 + 1e3 * excess, abs=0.05)
    text = scenario_toml(slow, ROBOT, 0.003, "slow", ["x.mcap"])
    assert f"#   predict_ahead_ms = {keys['predict_ahead_ms']:g}" in text.splitlines()
    assert companion(slow, ROBOT, 0.003, ["x.mcap"])["server_core"] == keys


def test_a_fit_the_flights_do_not_pin_is_refused(log: Path, tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    """Intervals of +-10 on the calibration (a held-out slow rig's sysid flights flown at
    8-10 cm): nothing is written and the exit status says so, unless --accept-wide."""
    import dataclasses

    from rtmpc.identify import untrusted

    r = fit([load_flight(log)], ROBOT, BANK)
    assert untrusted(r) == []
    wide = dataclasses.replace(r, ci95={**r.ci95, "mapping_error_3": 10.5,
                                        "inertia_scale": 10.8})
    why = untrusted(wide)
    assert len(why) == 2 and "calibration errors +-10.5" in why[0]
    monkeypatch.setattr(identify_cmd, "fit", lambda *a, **k: wide)
    out = tmp_path / "rig.toml"
    ns = _identify_args(log, out)
    assert identify_cmd.run(ns) == 3
    assert not out.exists() and "do not identify the rig" in capsys.readouterr().err
    ns.accept_wide = True
    assert identify_cmd.run(ns) == 0 and out.exists()
