"""The plant emulator's core reproduces a recorded reference flight to rounding.

`fly` drives `PlantCore` in lockstep (1 kHz advance, every DAC sync answered with a command for
the cycle after next) through seeded flights: a closed-loop take-off, hover, sideways move and
landing in the nominal rig; the same with mapping errors, gusting wind, frequent tether snags
and every kind of fault; and an open-loop fall to a crash with a fast actuator filter (steps
split at input changes). tests/data/make_emulator_reference.py recorded its digest (states,
Vicon poses, delivery times, DAC syncs, events, counters and the random streams' next draws)
in tests/data/emulator_fastpath_reference.npz; the test compares the current core with it.
The float forms of attitude math, amplifier and lift maps are held to their array forms bit
for bit.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import json
import math
from typing import Any

import numpy as np
import pytest

from plant_emulator.actuation import AmplifierChain, AmplifierScenario, LiftMaps
from protocol import (
    FLAG_ENABLE,
    REPO,
    DacCommand,
    decode_dac_sync,
    decode_vicon,
    encode_dac_command,
)
from robot_model import (
    allocate_unit_forces,
    attitude,
    load_actuators,
    load_robot_params,
    quat_mul_exp1,
    quat_to_euler_xyz1,
)

REFERENCE = REPO / "tests" / "data" / "emulator_fastpath_reference.npz"
SCENARIOS_DIR = REPO / "configs" / "scenarios"
CASES = ("nominal", "faults", "crash")
STATE_EVERY = 20  # ms between stored states
POS_TOL = 1e-9  # m, positions; also quaternion components, m/s, rad/s
TIME_TOL = 1e-12  # s, delivery times


def _fault_list(fault: Any) -> tuple[Any, ...]:
    """Every fault kind, most of them between take-off and landing of the "faults" case."""
    return (
        fault("mocap_duplicate", at=0.5, duration=0.4, trigger="takeoff", probability=0.5,
              count=2, delay=0.0002),
        fault("mocap_reorder", at=0.6, duration=0.5, trigger="takeoff", probability=0.3,
              delay=0.004),
        fault("second_body", at=0.7, duration=0.5, trigger="takeoff", body_name="spare",
              body_position=(0.3, -0.3, 0.0)),
        fault("dac_sync_lost", at=1.2, duration=0.03),
        fault("impulse", at=1.4, duration=0.04, force=(0.002, 0.0, 0.0),
              torque=(5e-6, 0.0, 0.0)),
        fault("mocap_loss", at=1.6, duration=0.1, probability=0.5),
        fault("mocap_delay", at=1.8, duration=0.02, delay=0.02),
        fault("mocap_outage", at=2.0, duration=0.03),
        fault("emulator_restart", at=2.2, duration=0.03),
    )


def _scenario(case: str, package: str) -> Any:
    scen = importlib.import_module(f"{package}.scenario")
    if case == "nominal":
        return scen.load_scenario("nominal", SCENARIOS_DIR)
    if case == "faults":
        sc = scen.load_scenario("mapping_error_33_wind_160", SCENARIOS_DIR)
        fault = importlib.import_module(f"{package}.faults").Fault
        return dataclasses.replace(sc, faults=_fault_list(fault),
                                   tether=dataclasses.replace(sc.tether, snag_rate=4.0))
    sc = scen.load_scenario("nominal", SCENARIOS_DIR)
    return dataclasses.replace(sc, actuator=dataclasses.replace(sc.actuator, cutoff_hz=400.0))


class _Pilot:
    """Position and tilt PD on the mean state (white box): amplitudes (V) at host time t."""

    def __init__(self, robot: Any, bank: Any, case: str) -> None:
        self.m, self.g = robot.mass, robot.gravity
        self.j = robot.inertia[0]
        self.l = robot.arm_x
        self.bank = bank
        self.v_max = bank.v_max
        self.case = case
        self.duration = {"nominal": 5.0, "faults": 3.0, "crash": 0.8}[case]

    def reference(self, t: float) -> tuple[float, float]:
        """(x, z) setpoint (m): climb to 0.3 m, move 0.15 m sideways and back, land."""
        z = 0.3 * min(1.0, max(0.0, (t - 0.1) / 0.6))
        if t > 3.4:
            z = 0.3 - 0.4 * min(1.0, (t - 3.4) / 1.0)
        x = 0.15 * math.sin(math.pi * min(1.0, max(0.0, (t - 1.2) / 1.6)))
        return x, z

    def amplitudes(self, x: np.ndarray, t: float) -> tuple[float, float, float, float]:
        """Module amplitudes (V) for the mean state x (13,) at host time t (s)."""
        if self.case == "crash":
            return (1100.0, 1100.0, 1100.0, 1100.0)
        if t > 4.5:
            return (0.0, 0.0, 0.0, 0.0)
        rx, rz = self.reference(t)
        ax = 36.0 * (rx - x[0]) - 8.4 * x[3]
        ay = 36.0 * (0.0 - x[1]) - 8.4 * x[4]
        az = 36.0 * (rz - x[2]) - 8.4 * x[5]
        ax, ay = (min(8.0, max(-8.0, a)) for a in (ax, ay))
        tv = self.m * np.array([ax, ay, az + self.g])
        qw, qx, qy, qz = x[6:10]
        rot = np.array([[1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qw * qz),
                         2 * (qx * qz + qw * qy)],
                        [2 * (qx * qy + qw * qz), 1 - 2 * (qx * qx + qz * qz),
                         2 * (qy * qz - qw * qx)],
                        [2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx),
                         1 - 2 * (qx * qx + qy * qy)]])
        b3 = rot[:, 2]
        thrust = max(0.0, float(tv @ b3))
        err = rot.T @ np.cross(b3, tv / np.linalg.norm(tv))
        tau = self.j * (900.0 * err[0:2] - 42.0 * x[10:12])
        f = allocate_unit_forces(np.array([thrust, tau[0], tau[1]]), self.l, self.l)
        v = np.minimum(self.bank.voltages(f), self.v_max)
        return (float(v[0]), float(v[1]), float(v[2]), float(v[3]))


def fly(case: str, package: str = "plant_emulator") -> dict[str, np.ndarray]:
    """Digest of one seeded lockstep flight by the core of `package` (see the module doc)."""
    core_mod = importlib.import_module(f"{package}.core")
    robot = load_robot_params()
    bank, dac = load_actuators()
    sc = _scenario(case, package)
    x0 = None
    if case == "crash":
        x0 = np.zeros(13)
        x0[2] = 0.4
        x0[6:10] = (math.cos(0.15), math.sin(0.15), 0.0, 0.0)
        x0[10:13] = (3.0, -2.0, 1.0)
    core = core_mod.PlantCore(robot, bank, dac, sc, np.random.default_rng(7), x0=x0)
    pilot = _Pilot(robot, bank, case)
    seq = 0
    states = []
    mocap: list[tuple[float, int, list[float]]] = []
    syncs: list[float] = []
    layout = hashlib.sha256()
    sync_bytes = hashlib.sha256()
    events: list[dict[str, object]] = []
    n = round(pilot.duration * 1000)
    for i in range(1, n + 1):
        for o in core.advance(i * 1e-3):
            if isinstance(o, core_mod.SyncDelivery):
                syncs.append(o.deliver_at)
                sync_bytes.update(o.data)
                seq += 1
                k = decode_dac_sync(o.data).cycle + 2
                amps = pilot.amplitudes(core.x_mean, core.t)
                core.receive_command(encode_dac_command(DacCommand(seq, k, amps, FLAG_ENABLE)),
                                     core.t)
            else:
                pkt = decode_vicon(o.data)
                robot_obj = pkt.find(sc.vicon.object_name)
                assert robot_obj is not None
                mocap.append((o.deliver_at, o.frame,
                              [*robot_obj.translation_mm, *robot_obj.rotation_rad]))
                layout.update(repr([(ob.name, ob.translation_mm if ob is not robot_obj else 0)
                                    for ob in pkt.objects]).encode())
                layout.update(str(pkt.frame).encode())
        if i % STATE_EVERY == 0:
            states.append(core.x)
        events.extend(core.drain_events())
    streams = [core._rng_vicon, core._rng_dac, core._rng_fault, core.disturbance.rng]
    if core.tether is not None:
        streams.append(core.tether.rng)
    return {
        "states": np.array(states),
        "mocap_t": np.array([m[0] for m in mocap]),
        "mocap_frame": np.array([m[1] for m in mocap], dtype=np.uint32),
        "mocap_pose": np.array([m[2] for m in mocap]),
        "sync_t": np.array(syncs),
        "hashes": np.array([layout.hexdigest(), sync_bytes.hexdigest()]),
        "next_draws": np.array([s.integers(0, 2**63) for s in streams], dtype=np.int64),
        "events": np.array(json.dumps(events)),
        "summary": np.array(json.dumps(core.summary())),
    }


def _same(a: object, b: object, tol: float) -> bool:
    """Equal JSON trees, floats within tol."""
    if isinstance(a, float) or isinstance(b, float):
        return isinstance(a, (int, float)) and isinstance(b, (int, float)) and (
            a == b or abs(a - b) <= tol)
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k], tol) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(u, v, tol) for u, v in zip(a, b, strict=True))
    return a == b


def _wrapped(d: np.ndarray) -> np.ndarray:
    return np.abs((d + np.pi) % (2.0 * np.pi) - np.pi)


@pytest.mark.parametrize("case", CASES)
def test_core_reproduces_reference_flight(case: str) -> None:
    with np.load(REFERENCE) as data:
        ref = {k.split("/", 1)[1]: data[k] for k in data.files if k.startswith(case + "/")}
    got = fly(case)
    for key in ("states", "mocap_t", "mocap_pose", "sync_t"):
        assert got[key].shape == ref[key].shape, key
    assert np.max(np.abs(got["states"] - ref["states"])) <= POS_TOL
    assert np.array_equal(got["mocap_frame"], ref["mocap_frame"])
    assert np.max(np.abs(got["mocap_t"] - ref["mocap_t"]), initial=0.0) <= TIME_TOL
    assert np.max(np.abs(got["sync_t"] - ref["sync_t"]), initial=0.0) <= TIME_TOL
    pose, ref_pose = got["mocap_pose"], ref["mocap_pose"]
    assert np.max(np.abs(pose[:, :3] - ref_pose[:, :3]), initial=0.0) <= POS_TOL * 1e3  # mm
    assert np.max(_wrapped(pose[:, 3:] - ref_pose[:, 3:]), initial=0.0) <= POS_TOL
    assert list(got["hashes"]) == list(ref["hashes"])
    assert np.array_equal(got["next_draws"], ref["next_draws"])
    assert _same(json.loads(str(got["events"])), json.loads(str(ref["events"])), POS_TOL)
    assert _same(json.loads(str(got["summary"])), json.loads(str(ref["summary"])), POS_TOL)


def test_quaternion_helpers_match_robot_model_to_the_bit() -> None:
    rng = np.random.default_rng(5)
    for i in range(3000):
        q = rng.standard_normal(4)
        if i % 3 == 0:
            q[1:3] *= 10.0 ** rng.uniform(-12.0, 0.0)  # near upright and gimbal lock
        q /= np.linalg.norm(q)
        r = rng.standard_normal(3) * 10.0 ** rng.uniform(-10.0, 0.5)  # small-angle branch too
        ref = attitude.quat_mul(q, attitude.quat_exp(r))
        assert np.array_equal(np.array(quat_mul_exp1(q.tolist(), *r.tolist())), ref)
        assert np.array_equal(np.array(quat_to_euler_xyz1(*q.tolist())),
                              attitude.quat_to_euler_xyz(q))


def test_amplifier_and_lift_maps_match_their_array_forms_to_the_bit() -> None:
    bank, dac = load_actuators()
    nominal = _scenario("nominal", "plant_emulator").amplifier
    rng = np.random.default_rng(6)
    for sc in (nominal, AmplifierScenario(0, (0.0,) * 4, (0.0,) * 4)):
        amp = AmplifierChain(sc, dac.amplifier_gain, dac.dac_full_scale)
        for _ in range(500):
            a = rng.uniform(0.0, 2100.0, 4) * (rng.random(4) > 0.1)
            v_dac = np.clip(a / amp.gain, 0.0, amp.fs)
            if amp.levels > 0.0:
                v_dac = np.round(v_dac * (amp.levels / amp.fs)) * (amp.fs / amp.levels)
            ref = a if amp.ideal else np.maximum(
                v_dac * amp.g + np.where(a > 0.0, amp.off, 0.0), 0.0)
            assert np.array_equal(np.array(amp.voltages(a.tolist())), ref)
    knots = [0.0, *bank.v_max, *(v for m in bank.maps for v in m.volts)]
    for true in (bank, bank.scaled((1.33, 0.67, 1.2, 0.9))):
        for cap in (bank.v_max, bank.v_max - 100.0):
            lift = LiftMaps(true, cap)
            for i in range(500):
                v = rng.uniform(-50.0, 2100.0, 4) if i % 3 else rng.choice(knots, 4)
                assert np.array_equal(np.array(lift.forces(v.tolist())),
                                      true.forces(np.minimum(v, cap)))
