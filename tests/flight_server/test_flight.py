"""FlightCore unit tests: request handling, DAC flags per mode, the applied-wrench queue,
watchdogs and the tube fallback.

Request handling runs against a synthetic rig (a robot resting where the test puts it: a
400 Hz Vicon feed of that pose and 330 Hz DAC syncs); watchdogs and the tube fallback fly in
lockstep with the emulator core (nominal scenario), with the feed cut by the harness.
"""

from __future__ import annotations

import itertools
import json
import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from flight_server.core import FlightCore, Mode, build_core
from hil import DEFAULT_CONFIG, LockstepResult, Step, make_pair, run_lockstep, synthetic_policy
from plant_emulator import MocapDelivery, SyncDelivery
from protocol import (
    DAC_TOPIC,
    FLAG_ENABLE,
    FLAG_KILL,
    FLAG_LAND,
    MOCAP_TOPIC,
    ConfigError,
    DacSync,
    ViconObject,
    ViconPacket,
    decode_dac_command,
    encode_dac_sync,
    encode_vicon,
)
from robot_model import forces_to_wrench

PERIOD = 1.0 / 330.0


class Rig:
    """The core fed a robot at rest at `p` (m): Vicon at 400 Hz with 0.2 mm / 1 mrad noise
    (seeded; an exact all-zero pose would read as occluded), DAC syncs at 330 Hz."""

    def __init__(self, core: FlightCore | None = None, p: tuple[float, float, float] = (0, 0, 0),
                 ) -> None:
        self.core = core if core is not None else build_core(DEFAULT_CONFIG)
        self.p = np.asarray(p, dtype=float)
        self.k = 0
        self.frame = 7000
        self.cycle = 0
        self.mocap = True
        self.sync = True
        self.outputs: list[Any] = []
        self.rng = np.random.default_rng(11)
        self.roll = 0.0  # rad, the Vicon attitude about x (0: upright)

    @property
    def now(self) -> float:
        return self.k * 1e-3

    def run(self, seconds: float, each: Any = None) -> None:
        for _ in range(round(seconds * 1000)):
            now = self.now
            # each datagram stamped at its arrival (between ticks), as the service does
            while (t_in := self.frame * 0.0025 - 17.5) <= now:  # frame 7000 arrives at t = 0
                if self.mocap:
                    mm = 1000.0 * self.p + 0.2 * self.rng.standard_normal(3)
                    rot = 1e-3 * self.rng.standard_normal(3) + (self.roll, 0.0, 0.0)
                    obj = ViconObject("robot", (mm[0], mm[1], mm[2]),
                                      (rot[0], rot[1], rot[2]))
                    self.core.on_mocap(encode_vicon(ViconPacket(self.frame, (obj,))), t_in)
                self.frame += 1
            while (t_in := self.cycle * PERIOD + 1.5e-4) <= now:
                if self.sync:
                    data = encode_dac_sync(DacSync(self.cycle, 500.0 + self.cycle * PERIOD))
                    self.core.on_dac_sync(data, t_in)
                self.cycle += 1
            out = self.core.tick(now)
            self.outputs.append(out)
            if each is not None:
                each(self)
            self.k += 1

    def req(self, cmd: str, **args: Any) -> tuple[bool, Any]:
        return self.core.request(cmd, args, self.now)

    def mode(self) -> str:
        return str(self.core.modes.state)


@pytest.fixture
def rig() -> Rig:
    r = Rig()
    r.run(0.3)  # the estimate warms up and the phase lock locks
    return r


@pytest.fixture
def high_rig() -> Rig:
    """The robot held 10 cm above the floor (a hand-held or tethered robot): `land` then
    flies a landing profile instead of touching down at once."""
    r = Rig(p=(0.0, 0.0, 0.1))
    r.run(0.3)
    return r


# ------------------------------------------------------------------ requests
def test_status_has_the_documented_fields_and_is_json(rig: Rig) -> None:
    ok, st = rig.req("status")
    assert ok
    for key in ("mode", "trajectory", "controller", "mocap", "dac", "latency_us", "estimate",
                "ukf", "counters", "events"):
        assert key in st
    assert st["mode"] == "IDLE" and st["trajectory"] is None and st["controller"] is None
    assert st["mocap"]["accepted"] >= 100 and st["mocap"]["rate_hz"] == pytest.approx(400, 5)
    assert st["dac"]["locked"] is True and st["dac"]["lost"] is False
    assert st["estimate"]["healthy"] is True
    assert np.allclose(st["estimate"]["p"], rig.p, atol=1e-3)
    json.dumps(st, allow_nan=False)  # plain JSON types only


def test_list_names_every_reference(rig: Rig) -> None:
    ok, res = rig.req("list")
    assert ok
    names = [t["name"] for t in res["trajectories"]]
    assert names == sorted(rig.core.references) and "saccade" in names
    sac = next(t for t in res["trajectories"] if t["name"] == "saccade")
    assert sac["policy"] is ("saccade" in rig.core.policies)
    assert sac["duration_s"] == pytest.approx(rig.core.references["saccade"].duration)


def test_unknown_command_is_refused_with_a_reason(rig: Rig) -> None:
    ok, why = rig.req("jump")
    assert not ok and "unknown command 'jump'" in why


def test_arm_needs_a_healthy_estimate() -> None:
    r = Rig()
    r.mocap = False
    r.run(0.3)
    ok, why = r.req("arm")
    assert not ok and "arm refused in mode IDLE: state estimate not healthy" in why
    assert r.core.counters["refused"] == 1 and r.mode() == "IDLE"
    r.mocap = True
    r.run(0.2)
    ok, res = r.req("arm")
    assert ok and res == {"mode": "ARMED", "from": "IDLE"}


def test_every_operator_command_through_the_core(high_rig: Rig) -> None:
    r = high_rig
    steps: list[tuple[str, dict[str, Any], bool, str]] = [
        ("takeoff", {}, False, "takeoff not allowed in mode IDLE"),
        ("land", {}, False, "land not allowed in mode IDLE"),
        ("arm", {}, True, "ARMED"),
        ("arm", {}, False, "arm not allowed in mode ARMED"),
        ("hover", {}, False, "hover not allowed in mode ARMED"),
        ("disarm", {}, True, "IDLE"),
        ("arm", {}, True, "ARMED"),
        ("abort", {}, True, "IDLE"),  # abort on the ground disarms
        ("arm", {}, True, "ARMED"),
        ("takeoff", {}, True, "TAKEOFF"),
        ("disarm", {}, False, "disarm refused in mode TAKEOFF: flying"),
        ("fly", {"name": "saccade", "controller": "baseline"}, False,
         "fly refused in mode TAKEOFF: fly starts on the ground"),
        ("hover", {}, True, "HOVER"),
        ("land", {}, True, "LANDING"),
        ("hover", {}, True, "HOVER"),
        ("abort", {}, True, "RECOVERY"),
    ]
    for cmd, args, accepted, expect in steps:
        ok, res = r.req(cmd, **args)
        assert ok is accepted, (cmd, res)
        if accepted:
            assert res["mode"] == expect and r.mode() == expect
        else:
            assert expect in res, (cmd, res)
        r.run(0.005)
    # RECOVERY lands by itself (the robot rests upright and still): it is already LANDING
    assert r.mode() == "LANDING"
    ok, res = r.req("kill")
    assert ok and r.mode() == "KILLED"
    for cmd in ("arm", "takeoff", "land", "hover", "abort", "disarm"):
        ok, why = r.req(cmd)
        assert not ok and f"{cmd} refused in mode KILLED: reset first" in why
    assert r.req("kill")[0]  # kill is never refused
    ok, res = r.req("reset")
    assert ok and res == {"mode": "IDLE", "from": "KILLED"}
    assert r.core.counters["refused"] == 6 + 6
    kinds = [e["event"] for e in r.core.events]
    assert kinds.count("arm") == 3 and kinds.count("kill") == 2 and kinds[-1] == "reset"


def test_land_on_the_floor_touches_down_at_once(rig: Rig) -> None:
    r = rig
    assert r.req("arm")[0] and r.req("takeoff")[0]
    r.run(0.005)
    ok, res = r.req("land")
    assert ok and res["mode"] == "LANDING"
    r.run(0.005)
    assert r.mode() == "LANDED"
    assert r.core.events[-1]["why"] == "touchdown (reference on the floor)"


def test_fly_checks_name_controller_policy_and_start_tolerance(rig: Rig) -> None:
    r = rig
    assert r.req("arm")[0]
    ok, why = r.req("fly")
    assert not ok and "fly needs a trajectory name" in why
    ok, why = r.req("fly", name="nowhere", controller="baseline")
    assert not ok and "'nowhere' has no loaded policy/reference" in why
    ok, why = r.req("fly", name="saccade", controller="pid")
    assert not ok and "controller must be one of nn, baseline, got 'pid'" in why
    if "saccade" not in r.core.policies:
        ok, why = r.req("fly", name="saccade", controller="nn")
        assert not ok and "'saccade' has no loaded policy/reference" in why
    ok, res = r.req("fly", name="saccade", controller="baseline")
    assert ok and res == {"mode": "TRACKING(saccade)", "from": "ARMED"}
    r.run(0.01)
    ok, st = r.req("status")
    assert st["mode"] == "TRACKING(saccade)" and st["trajectory"] == "saccade"
    assert st["controller"] == "baseline"


@pytest.mark.parametrize("offset, accepted", [(0.025, True), (0.035, False)])
def test_fly_start_tolerance(offset: float, accepted: bool) -> None:
    r = Rig(p=(offset, 0.0, 0.0))
    r.run(0.3)
    assert r.req("arm")[0]
    ok, res = r.req("fly", name="saccade", controller="baseline")
    assert ok is accepted
    if not accepted:
        assert "fly refused in mode ARMED: robot is 3.5 cm from the start of 'saccade' " \
               "(tolerance 3.0 cm)" in res
        assert r.mode() == "ARMED"


# ------------------------------------------------------------------ DAC commands
def _last_cmd(r: Rig) -> Any:
    data = r.outputs[-1].dac
    assert data is not None
    return decode_dac_command(data)


def test_no_dac_command_before_the_phase_lock() -> None:
    r = Rig()
    r.sync = False
    r.run(0.1)
    assert all(o.dac is None for o in r.outputs)
    r.sync = True
    r.run(0.1)
    assert r.outputs[-1].dac is not None


def test_dac_flags_and_amplitudes_per_mode(high_rig: Rig) -> None:
    r = high_rig
    c = _last_cmd(r)
    assert r.mode() == "IDLE" and c.flags == 0 and c.amplitudes == (0.0, 0.0, 0.0, 0.0)
    r.req("arm")
    r.run(0.002)
    c = _last_cmd(r)
    assert c.flags == FLAG_ENABLE and c.amplitudes == (0.0, 0.0, 0.0, 0.0)
    r.req("takeoff")
    r.run(0.002)
    c = _last_cmd(r)
    assert c.flags == FLAG_ENABLE and min(c.amplitudes) > 500.0
    assert max(c.amplitudes) <= max(r.core.bank.v_max)
    r.req("land")
    r.run(0.002)
    c = _last_cmd(r)
    assert c.flags == FLAG_ENABLE | FLAG_LAND and min(c.amplitudes) > 0.0
    r.req("abort")
    r.run(0.002)
    assert _last_cmd(r).flags & FLAG_ENABLE
    r.req("kill")
    r.run(0.002)
    c = _last_cmd(r)
    assert c.flags == FLAG_KILL and c.amplitudes == (0.0, 0.0, 0.0, 0.0)
    # commands target cycles ahead of the sender, with increasing sequence numbers
    cmds = [decode_dac_command(o.dac) for o in r.outputs if o.dac is not None]
    seqs = [x.seq for x in cmds]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    assert all(b.cycle >= a.cycle for a, b in itertools.pairwise(cmds))


def test_the_ukf_is_told_the_wrench_of_the_cycle_acting_now(rig: Rig) -> None:
    """Each command's wrench acts from its cycle's start plus actuation_delay; a newer command
    for the same cycle replaces the older one."""
    r = rig
    core = r.core
    r.req("arm")
    r.run(0.01)
    assert np.all(core.u_applied == 0.0)  # nothing driven on the ground
    r.req("takeoff")
    sent: dict[int, np.ndarray] = {}
    act: dict[int, float] = {}
    checks = 0

    def each(rr: Rig) -> None:
        nonlocal checks
        out = rr.outputs[-1]
        if out.dac is not None:
            c = decode_dac_command(out.dac)
            sent[c.cycle] = forces_to_wrench(core.bank.forces(np.array(c.amplitudes)),
                                             core.robot.arm_x, core.robot.arm_y)
            act[c.cycle] = core.phase.cycle_time(c.cycle) + core.cfg.actuation_delay
        # the wrench used by the UKF on the next tick
        nxt = rr.now + 1e-3
        due = [k for k, t in act.items() if t <= nxt]
        if due:
            k = max(due, key=lambda k: act[k])
            core_next = _peek_applied(core, nxt)
            # equal up to the round-off of inverting the f2v map (~1e-16 N per module)
            assert np.allclose(core_next, sent[k], rtol=1e-9, atol=1e-15)
            checks += 1

    r.run(0.1, each)
    assert checks > 80
    assert np.any(core.u_applied != 0.0)


def _peek_applied(core: FlightCore, t: float) -> np.ndarray:
    u = core.u_applied
    for t_act, w in core.applied_queue():
        if t_act <= t:
            u = w
    return u


# ------------------------------------------------------------------ watchdogs (lockstep)
def _flight(steps: list[Step], duration: float, core: FlightCore | None = None,
            deliver: Any = None, stop: Any = None) -> LockstepResult:
    c, plant = make_pair("nominal", seed=3, core=core)
    return run_lockstep(c, plant, steps, duration, deliver=deliver, stop=stop)


def _ev(res: LockstepResult) -> list[tuple[float, str, str, str]]:
    return [(float(e["t"]), str(e["event"]), str(e["to"]), str(e["why"]))
            for e in res.core.events]


def test_tipped_over_on_the_floor_while_driven_is_killed_by_the_mocap_pose(rig: Rig) -> None:
    """A robot lying on its side while the drive is on (a takeoff gone wrong): judged on the
    measured pose, whatever the estimate makes of a driven robot held by the floor."""
    assert rig.req("arm")[0] and rig.req("takeoff")[0]
    rig.run(0.05)
    assert rig.mode() == "TAKEOFF"
    rig.roll = math.radians(70.0)  # on its side, on the floor
    t_tip = rig.now
    rig.run(0.2)
    assert rig.mode() == "KILLED"
    ev = [e for e in rig.core.events if e["event"] == "crash"]
    assert ev and ev[0]["why"] == "robot tipped over on the floor"
    # crash_hold (50 ms) after the first tilted pose, which the filter lag delays by 3 ms
    assert 0.05 <= ev[0]["t"] - t_tip <= 0.06


def test_mocap_timeout_recovery_blind_descent_then_kill() -> None:
    t_cut = 1.5
    last: list[float] = []

    def deliver(d: MocapDelivery | SyncDelivery) -> bool:
        if isinstance(d, MocapDelivery):
            if d.deliver_at >= t_cut:
                return False
            last.append(d.deliver_at)
        return True

    res = _flight([Step(0.5, "arm"), Step(0.6, "takeoff")], t_cut + 2.2, deliver=deliver)
    ev = _ev(res)
    lost = next(e for e in ev if e[1] == "mocap_lost")
    assert lost[2] == "RECOVERY" and "no mocap for" in lost[3]
    assert 0.1 < lost[0] - last[-1] <= 0.102
    killed = next(e for e in ev if e[1] == "kill")
    assert killed[2] == "KILLED" and "no mocap for 2.00 s" in killed[3]
    assert 2.0 < killed[0] - last[-1] <= 2.002
    # from the filter giving up its coast (max_coast_s 0.3 s after the last pose's stamp,
    # before mocap_land_after) to the kill: blind descent at 85% of the weight, no torque,
    # not a controller chasing the lost filter's zero estimate
    w = res.core.robot.weight
    u = res.column("u")
    healthy = res.column("est_healthy").astype(bool)
    gave_up = res.t[(res.t > last[-1]) & ~healthy][0]
    assert 0.29 < gave_up - last[-1] < 0.31
    blind = (res.t >= gave_up) & (res.t < killed[0])
    assert blind.sum() > 1500
    assert np.allclose(u[blind], [0.85 * w, 0.0, 0.0])
    assert res.core.counters["mocap_lost"] == 1
    assert res.modes()[-1] == "KILLED"
    assert np.all(res.column("amps")[res.t > killed[0]] == 0.0)


def test_dac_sync_lost_kills() -> None:
    t_cut = 1.2
    res = _flight([Step(0.5, "arm"), Step(0.6, "takeoff")], t_cut + 0.2,
                  deliver=lambda d: not (isinstance(d, SyncDelivery) and d.deliver_at >= t_cut))
    ev = _ev(res)
    assert ev[-1][1:3] == ("dac_lost", "KILLED") and ev[-1][3] == "DAC sync lost"
    lost_after = ev[-1][0] - t_cut
    assert 0.05 - PERIOD < lost_after <= 0.052  # lost_timeout_ms = 50 after the last sync


def test_geofence_exit_goes_to_recovery() -> None:
    core = build_core(DEFAULT_CONFIG)
    core.cfg = replace(core.cfg, geofence_max=(1.0, 1.0, 0.05))  # a 5 cm ceiling
    res = _flight([Step(0.5, "arm"), Step(0.6, "takeoff")], 2.5, core=core)
    ev = _ev(res)
    fence = next(e for e in ev if e[1] == "geofence")
    assert fence[2] == "RECOVERY" and "left the geofence" in fence[3]
    i = int(np.searchsorted(res.t, fence[0]))
    assert res.column("est_p")[i, 2] > 0.05 >= res.column("est_p")[i - 1, 2]
    assert res.core.counters["geofence"] == 1


def test_tube_exit_engages_the_fallback_which_lands() -> None:
    core = build_core(DEFAULT_CONFIG)
    ref = core.references["saccade"]
    # a policy that only holds the robot down (thrust 0.9 m g) with a 1 cm position tube:
    # the reference leaves, the state stays, the tube is left
    pol = synthetic_policy(ref, np.random.default_rng(5), hidden=16,
                           thrust=0.9 * core.robot.weight, half_width_m=0.01)
    core.policies["saccade"] = pol
    res = _flight([Step(0.5, "arm"), Step(0.8, "fly", {"name": "saccade", "controller": "nn"})],
                  ref.duration + 3.0, core=core,
                  stop=lambda c, p: str(c.modes.state) == "LANDED")
    ev = _ev(res)
    kinds = [(e[1], e[2]) for e in ev]
    assert kinds[:3] == [("arm", "ARMED"), ("fly", "TRACKING(saccade)"),
                         ("tube_exit", "RECOVERY")]
    assert kinds[-1] == ("landed", "LANDED")
    exit_ev = ev[2]
    assert exit_ev[3].startswith("outside the tube: ") and "p" in exit_ev[3]
    # the reference had moved out of the 1 cm tube, for more than exit_after_s
    t_traj = exit_ev[0] - 0.8
    k = round(t_traj / ref.dt)
    assert float(np.max(np.abs(ref.x[k, 0:3] - ref.x[0, 0:3]))) > 0.01
    assert res.core.counters["tube_exits"] == 1 and res.core.counters["fallback_engaged"] == 1
    inside = res.column("tube_inside")
    tr = np.array([m.startswith("TRACKING") for m in res.modes()])
    assert inside[tr][0] is True and inside[tr][-1] is False
    assert res.plant.crash is None
    assert all(math.isfinite(float(v)) for v in res.column("tube_margin")[tr])
    assert res.core.modes.mode is Mode.LANDED


def test_alternative_policy_files_are_not_loaded_as_the_shipped_one(tmp_path: Path) -> None:
    from flight_server.core import load_artifacts
    from hil import synthetic_policy
    from protocol import load_reference, save_policy, save_reference

    ref = load_reference(DEFAULT_CONFIG.parent.parent / "references" / "saccade.npz")
    save_reference(tmp_path / "refs" / "saccade.npz", ref)
    shipped = synthetic_policy(ref, np.random.default_rng(1), hidden=16)
    small = synthetic_policy(ref, np.random.default_rng(2), hidden=8)
    save_policy(tmp_path / "pols" / "saccade.npz", shipped)
    save_policy(tmp_path / "pols" / "saccade_h8.npz", small)  # sorts after saccade.npz
    refs, pols = load_artifacts(tmp_path / "refs", tmp_path / "pols")
    assert set(refs) == {"saccade"} and set(pols) == {"saccade"}
    assert pols["saccade"].hidden == 16


class _Recorder:
    """A policy slot filler: thrust `f` N, no torque; records the attitude it is shown."""

    def __init__(self, f: float) -> None:
        self.f = f
        self.q_seen: list[np.ndarray] = []
        self.pv_seen: list[np.ndarray] = []   # (6,) position and velocity shown
        self.omega_nn = np.zeros(3)

    def __call__(self, p: np.ndarray, v: np.ndarray, q: np.ndarray, omega: np.ndarray,
                 t: float, out: np.ndarray) -> np.ndarray:
        self.q_seen.append(np.array(q, dtype=float))
        self.pv_seen.append(np.concatenate((p, v)))
        out[:] = (self.f, 0.0, 0.0)
        return out


def _fly_recorder(core: FlightCore, f: float, seconds: float,
                  f_ext: np.ndarray | None = None, p0: tuple[float, float, float] = (0, 0, 0),
                  each: Any = None) -> tuple[Rig, _Recorder, list[np.ndarray]]:
    """Fly the saccade from rest at p0 with the recorder in the policy slot (no tube); returns
    the rig, the recorder and the wrench commanded at each tracking tick (`each(rig)` runs
    after every tracking tick)."""
    if f_ext is not None:
        orig = core.ukf.estimate
        core.ukf.estimate = lambda now: replace(orig(now), f_ext=f_ext)  # type: ignore
    r = Rig(core, p=p0)
    r.run(0.3)
    assert r.req("arm")[0]
    r.run(0.05)
    assert r.req("fly", name="saccade", controller="nn")[0]
    rec = _Recorder(f)
    core.flight.policy = rec  # type: ignore[assignment]
    core.flight.tube = None
    us: list[np.ndarray] = []

    def step(rr: Rig) -> None:
        us.append(rr.core.u.copy())
        if each is not None:
            each(rr)

    r.run(seconds, each=step)
    return r, rec, us


def test_the_policy_is_shown_the_external_force_as_a_tilted_gravity() -> None:
    """With the estimate reporting a 2 mN push in +x, the policy sees the attitude turned by
    atan(2 mN / m g) about y (an upright robot looks tilted towards +x: the thrust that
    cancels the push points to -x) and its thrust is scaled by |m g e3 - F| / m g."""
    core = build_core(DEFAULT_CONFIG)
    assert core.comp is not None
    f_ext = np.array([2.0e-3, 0.0, 0.0])
    weight = core.robot.weight
    _, rec, us = _fly_recorder(core, weight, 0.8, f_ext=f_ext)
    tilt = math.atan2(2.0e-3, weight)
    q = rec.q_seen[-1]
    bz = 2.0 * np.array([q[1] * q[3] + q[0] * q[2], q[2] * q[3] - q[0] * q[1], 0.0])
    bz[2] = 1.0 - 2.0 * (q[1] ** 2 + q[2] ** 2)
    # the robot rests upright: the perceived body z leans to +x by the tilt
    assert math.degrees(math.atan2(bz[0], bz[2])) == pytest.approx(math.degrees(tilt),
                                                                   abs=0.3)
    assert abs(bz[1]) < 0.01
    assert us[-1][0] == pytest.approx(weight * math.hypot(1.0, 2.0e-3 / weight), rel=1e-9)
    # without compensation the policy sees the attitude the estimate has
    plain = build_core(DEFAULT_CONFIG)
    plain.comp = None
    _, rec2, us2 = _fly_recorder(plain, weight, 0.8, f_ext=f_ext)
    q2 = rec2.q_seen[-1]
    assert 2.0 * math.degrees(math.acos(min(1.0, abs(float(q2[0]))))) < 0.5
    assert us2[-1][0] == weight


def test_the_policy_is_shown_its_reference_horizontally_until_liftoff() -> None:
    """A robot set down 2 cm off the start: on the floor the policy is shown the reference's
    horizontal position (not the 2 cm error) and the estimate's velocity; from the robot's
    liftoff the shown position goes smoothly to the estimate, which it equals 0.8 s later
    (the anchor's blend_s)."""
    core = build_core(DEFAULT_CONFIG)
    assert core.anchor is not None and core.ctrl_cfg.anchor is not None
    blend = core.ctrl_cfg.anchor.blend_s
    est_p: list[np.ndarray] = []
    est_v: list[np.ndarray] = []
    ref_p: list[np.ndarray] = []

    def climb(rr: Rig) -> None:   # the Vicon sees the robot rise 5 cm/s from t = 0.6 s
        t = len(est_p) * 1e-3
        rr.p[2] = max(0.0, 0.05 * (t - 0.6))
        e = rr.core.ukf.estimate(rr.now)
        est_p.append(e.p.copy())
        est_v.append(e.v.copy())
        fl = rr.core.flight
        assert fl.track is not None
        ref_p.append(fl.track.sample(rr.now - fl.t0)[0][0:3])

    rig, rec, _ = _fly_recorder(core, core.robot.weight, 0.6 + 0.4 + blend + 0.2,
                                p0=(0.02, 0.0, 0.0), each=climb)
    seen = np.asarray(rec.pv_seen)[:, 0:3]
    est = np.asarray(est_p)[: len(seen)]
    assert abs(est[500, 0] - 0.02) < 1e-3             # the estimate has the robot 2 cm off
    ref = np.asarray(ref_p)[: len(seen)]
    # the policy sees the reference's own horizontal position, not the 2 cm error
    np.testing.assert_allclose(seen[:500, 0:2], ref[:500, 0:2], atol=1e-12)
    np.testing.assert_allclose(np.asarray(rec.pv_seen)[:500, 3:6], est_v[:500], atol=1e-12)
    lift = core.anchor.lifted_at
    assert lift is not None and 0.6 < lift < 0.95
    k = round(lift * 1e3)
    off = est[:, 0:2] - seen[:, 0:2]                  # the anchor's offset
    # at liftoff: the 2 cm the robot was set off less the reference's own advance
    np.testing.assert_allclose(off[k - 1], est[k - 1, 0:2] - ref[k - 1, 0:2], atol=1e-9)
    assert np.linalg.norm(off[k - 1]) > 0.015
    d = np.linalg.norm(np.diff(off[k - 5: k + round(blend * 1e3) + 5], axis=0), axis=1)
    assert d.max() < 1e-3                             # m per tick: no jump at or after liftoff
    assert not core.anchor.active
    st = core.status(rig.now)["anchor"]
    assert st["lifted_at_s"] == lift
    np.testing.assert_allclose(st["offset_at_lift_m"], off[k - 1], atol=1e-3)
    np.testing.assert_allclose(seen[-50:, 0:2], est[-50:, 0:2], atol=1e-12)
    np.testing.assert_allclose(seen[:, 2], est[:, 2], atol=1e-12)   # height never shifted
    # without the anchor the policy is shown the estimate from the first tick
    plain = build_core(DEFAULT_CONFIG)
    plain.anchor = None
    _, rec2, _ = _fly_recorder(plain, plain.robot.weight, 0.5, p0=(0.02, 0.0, 0.0))
    assert abs(rec2.pv_seen[-1][0] - 0.02) < 1e-3


def test_every_accepted_pose_and_every_command_sent_is_handed_to_the_log(high_rig: Rig) -> None:
    """TickOutput.logs: one /mocap message per accepted pose (frame, arrival, pose, body) and
    one /dac message per command sent (cycle, amplitudes, the wrench they came from)."""
    r = high_rig
    r.req("arm")
    r.req("takeoff")
    r.outputs.clear()
    accepted0 = r.core.mocap.counters["accepted"]
    r.run(0.2)
    logs = [m for o in r.outputs for m in o.logs]
    poses = [m for topic, m in logs if topic == MOCAP_TOPIC]
    cmds = [m for topic, m in logs if topic == DAC_TOPIC]
    assert len(poses) == r.core.mocap.counters["accepted"] - accepted0 > 70
    assert [p["frame"] for p in poses] == list(range(poses[0]["frame"],
                                                    poses[0]["frame"] + len(poses)))
    assert all(p["body"] == "robot" and len(p["q"]) == 4 for p in poses)
    np.testing.assert_allclose([p["p"] for p in poses], [[0.0, 0.0, 0.1]] * len(poses),
                               atol=2e-3)
    np.testing.assert_allclose(np.diff([p["t"] for p in poses]), 0.0025, atol=1.1e-3)
    sent = [decode_dac_command(o.dac) for o in r.outputs if o.dac is not None]
    assert [c["seq"] for c in cmds] == [c.seq for c in sent] and len(sent) > 60
    assert [c["cycle"] for c in cmds] == [c.cycle for c in sent]
    assert [tuple(c["amps"]) for c in cmds] == [c.amplitudes for c in sent]
    assert all(c["t_cycle"] > c["t"] for c in cmds)  # a command leaves before its cycle
    # the wrench it came from: the controller's command, thrust near the weight
    f = np.array([c["wrench"][0] for c in cmds])
    assert np.all(f > 0.5 * r.core.robot.weight) and np.all(f < 2.0 * r.core.robot.weight)


def test_predict_ahead_controls_the_state_the_command_will_meet(tmp_path: Path) -> None:
    """[core] predict_ahead_ms: the controller acts on the UKF's mean carried `ahead` past the
    tick under the wrenches sent and not yet acting, and on the reference there; the flight
    log and the flight's events keep the tick's own time and estimate. The rig is
    latency_plus_10ms's (actuator delay 12.5 ms, nominal's 2.5 ms + 10): the settings a
    bring-up gives it."""
    from hil.runconfig import write_run_config

    ahead = 0.010
    files = write_run_config(tmp_path, core={"predict_ahead_ms": 10.0,
                                             "actuation_delay_ms": 13.0})
    core = build_core(files.config)
    assert core.cfg.predict_ahead == pytest.approx(ahead)
    assert core.cfg.actuation_delay == pytest.approx(0.013)
    seen: list[tuple[float, float, float, float]] = []
    durations: set[float] = set()
    track = core.geo.track

    def spy(est: Any, x_ref: np.ndarray, u_ref: np.ndarray, dt: float) -> np.ndarray:
        now = float(core._last_tick or 0.0)
        want = core.ukf.estimate_ahead(now, ahead, core.sender.applied)
        np.testing.assert_array_equal(est.p, want.p)
        np.testing.assert_array_equal(est.omega, want.omega)
        fl = core.flight
        assert fl.track is not None
        np.testing.assert_array_equal(x_ref[0:3], fl.track.sample(now + ahead - fl.t0)[0][0:3])
        if core.modes.mode is Mode.TAKEOFF:
            durations.add(fl.track.duration)
        assert core._last_est is not None and core._last_est.t == now
        seen.append((now, float(est.t), float(est.p[2]), float(core._last_est.p[2])))
        return track(est, x_ref, u_ref, dt)

    core.geo.track = spy   # type: ignore[method-assign]
    c, plant = make_pair("latency_plus_10ms", seed=3, core=core)
    res = run_lockstep(c, plant, [Step(0.5, "arm"), Step(0.6, "takeoff")], 2.5)
    assert len(seen) > 300
    assert all(t_est == pytest.approx(now + ahead, abs=1e-12) for now, t_est, _, _ in seen)
    # while it climbs, the predicted height leads the tick's own estimate
    climb = [z_c - z for _now, _t, z_c, z in seen if 0.02 < z < 0.15]
    assert len(climb) > 50 and float(np.mean(climb)) > 0.0
    # the log holds the tick's estimate, not the prediction
    i = int(np.searchsorted(res.t, seen[-1][0]))
    assert res.column("est_p")[i, 2] == seen[-1][3]
    # the takeoff ends when its reference does on the tick's clock, not `ahead` earlier
    ev = _ev(res)
    start = next(e for e in ev if e[1] == "takeoff")[0]
    done = next(e for e in ev if e[1] == "takeoff_done")[0]
    (duration,) = durations
    assert duration <= done - start < duration + 0.002
    assert res.modes()[-1] == "HOVER"


def test_the_policy_sees_the_predicted_translation_and_the_ticks_attitude(
        tmp_path: Path) -> None:
    """[core] predict_policy: "translation" (the default) hands the policy the predicted
    position and velocity with the tick's attitude and body rate; "all" the whole
    prediction; without a prediction the tick's estimate."""
    from hil.runconfig import write_run_config

    for policy, keys in (("translation", {}), ("all", {"predict_policy": "all"})):
        files = write_run_config(tmp_path / policy, core={"predict_ahead_ms": 10.0,
                                                          "actuation_delay_ms": 13.0, **keys})
        core = build_core(files.config)
        assert core.cfg.predict_policy == policy
        c, plant = make_pair("latency_plus_10ms", seed=3, core=core)
        run_lockstep(c, plant, [Step(0.5, "arm"), Step(0.6, "takeoff")], 1.4)
        now = core._last_tick
        assert now is not None and core._last_est is not None
        pred = core.ukf.estimate_ahead(now, 0.010, core.sender.applied)
        seen = core._policy_view(pred, core._last_est)
        np.testing.assert_array_equal(seen.p, pred.p)
        np.testing.assert_array_equal(seen.v, pred.v)
        want = core._last_est if policy == "translation" else pred
        np.testing.assert_array_equal(seen.q, want.q)
        np.testing.assert_array_equal(seen.omega, want.omega)
        assert float(np.abs(pred.omega - core._last_est.omega).max()) > 0.0
        assert core._policy_view(core._last_est, core._last_est) is core._last_est
    with pytest.raises(ConfigError, match="predict_policy"):
        build_core(write_run_config(tmp_path / "bad", core={"predict_policy": "rates"}).config)
