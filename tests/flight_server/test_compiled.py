"""The compiled hot path (numba kernels) against the NumPy reference.

Lockstep flights of the policy (saccade, flip) flown once on each path agree to 1e-10
relative (each channel against its largest magnitude in the flight) and compile nothing
during the ticks; each kernel agrees with its reference on random inputs.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from flight_server.control import (
    AmplitudeAllocator,
    CompiledAllocator,
    CompiledGeometricController,
    CompiledPolicyRuntime,
    CompiledReferenceTrack,
    CompiledTubeMonitor,
    GeometricController,
    PolicyRuntime,
    ReferenceTrack,
    TubeConfig,
    TubeMonitor,
    chain_kernels,
    load_controller_config,
)
from flight_server.control import kernels as control_kernels
from flight_server.core import build_core
from flight_server.core.config import core_config_from
from flight_server.estimator import CompiledUkf, Ukf, load_ukf_config
from flight_server.estimator import kernels as estimator_kernels
from hil import LockstepResult, Step, make_pair, run_lockstep, synthetic_policy
from hil.lockstep import DEFAULT_CONFIG
from plant_emulator import MocapDelivery, SyncDelivery
from protocol import REPO, ConfigError, Section, load_policy, load_reference, nominal_rows
from robot_model import ActuatorBank, ForceVoltageMap, load_actuators, load_robot_params

RTOL = 1e-10
KERNELS = estimator_kernels.KERNELS + control_kernels.KERNELS + chain_kernels.KERNELS
ROBOT = load_robot_params(REPO / "configs" / "robot.toml")
UKF_CFG = load_ukf_config(REPO / "configs" / "estimator.toml")


def _signatures() -> list[int]:
    return [len(k.signatures) for k in KERNELS]


def _close(a: np.ndarray, b: np.ndarray, what: str) -> None:
    """|a - b| <= RTOL * (largest |b| of the channel); channels along the last axis."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    scale = np.max(np.abs(b.reshape(-1, b.shape[-1])), axis=0) if b.ndim else abs(b)
    scale = np.where(scale > 0.0, scale, 1.0)
    err = np.max(np.abs(a - b) / scale)
    assert err <= RTOL, f"{what}: relative error {err:.3g}"


# ------------------------------------------------------------------ lockstep flights
def _fly(name: str, compiled: bool, controller: str = "nn"
         ) -> tuple[LockstepResult, list[int]]:
    core = build_core(DEFAULT_CONFIG, compiled=compiled)
    before = _signatures()
    core, plant = make_pair("nominal", seed=1, core=core)
    # through the maneuver segment (the saccade's 2.07-2.54 s, the flip's 2.0-2.84 s)
    end = max(seg[1] for seg in core.references[name].segments)
    steps = [Step(0.5, "arm"), Step(1.0, "fly", {"name": name, "controller": controller})]
    res = run_lockstep(core, plant, steps, 1.0 + end + 0.3)
    grew = [a - b for a, b in zip(_signatures(), before, strict=True)]
    return res, grew


@pytest.mark.parametrize(("name", "controller"), [("saccade", "nn"), ("flip", "nn"),
                                                  ("saccade", "baseline")])
def test_compiled_flight_agrees_with_the_reference_and_compiles_nothing_in_flight(
        name: str, controller: str) -> None:
    """The policy (UKF, policy, tube, allocation) and the baseline (geometric controller)."""
    if controller == "nn" and not (REPO / "policies" / f"{name}.npz").exists():
        pytest.skip(f"policies/{name}.npz not trained")
    ref, _ = _fly(name, False, controller)
    fast, grew = _fly(name, True, controller)
    assert isinstance(fast.core.ukf, CompiledUkf) and type(ref.core.ukf) is Ukf
    assert isinstance(fast.core.geo, CompiledGeometricController)
    assert isinstance(fast.core.alloc, CompiledAllocator)
    assert grew == [0] * len(KERNELS), "a kernel compiled during the flight"
    assert [(e["event"], e["to"]) for e in fast.core.events] == \
        [(e["event"], e["to"]) for e in ref.core.events]
    assert str(fast.core.modes.state) == f"TRACKING({name})"
    assert fast.modes() == ref.modes()
    for key in ("est_p", "est_v", "est_q", "est_omega", "est_tau_ext", "est_f_ext", "u",
                "amps"):
        _close(fast.column(key), ref.column(key), key)
    _close(fast.x, ref.x, "truth")
    assert fast.core.ukf.counters == ref.core.ukf.counters


def _outage(compiled: bool) -> tuple[LockstepResult, list[int]]:
    """Takeoff, then 400 ms without poses in the air: the core loses the mocap (RECOVERY,
    then a blind descent), the filter coasts past max_coast_s (0.3 s) and re-initialises."""
    core = build_core(DEFAULT_CONFIG, compiled=compiled)
    before = _signatures()
    core, plant = make_pair("nominal", seed=2, core=core)

    def deliver(d: MocapDelivery | SyncDelivery) -> bool:
        return not (isinstance(d, MocapDelivery) and 2.0 <= d.deliver_at < 2.4)

    res = run_lockstep(core, plant, [Step(0.5, "arm"), Step(0.6, "takeoff")], 3.5,
                       deliver=deliver)
    return res, [a - b for a, b in zip(_signatures(), before, strict=True)]


def test_compiled_flight_through_a_mocap_outage_agrees_with_the_reference() -> None:
    ref, _ = _outage(False)
    fast, grew = _outage(True)
    assert grew == [0] * len(KERNELS), "a kernel compiled during the flight"
    assert "mocap_lost" in [e["event"] for e in ref.core.events]
    assert ref.core.ukf.counters["coast_lost"] > 0
    assert [(e["event"], e["to"]) for e in fast.core.events] == \
        [(e["event"], e["to"]) for e in ref.core.events]
    assert fast.modes() == ref.modes()
    assert fast.core.ukf.counters == ref.core.ukf.counters
    for key in ("est_p", "est_v", "est_q", "est_omega", "u", "amps"):
        _close(fast.column(key), ref.column(key), key)
    _close(fast.x, ref.x, "truth")


def test_config_switch_selects_the_path() -> None:
    assert type(build_core(DEFAULT_CONFIG, compiled=False).ukf) is Ukf
    core = build_core(DEFAULT_CONFIG)
    assert core.cfg.compiled and isinstance(core.ukf, CompiledUkf)
    runtimes = list(core._runtimes.values())
    assert runtimes and all(isinstance(r[0], CompiledPolicyRuntime)
                            and isinstance(r[1], CompiledTubeMonitor) for r in runtimes)


def test_config_key_compiled() -> None:
    assert core_config_from(Section({}, "server.toml"), 1000).compiled
    off = Section({"core": {"compiled": False}}, "server.toml")
    assert not core_config_from(off, 1000).compiled
    with pytest.raises(ConfigError, match="compiled"):
        core_config_from(Section({"core": {"compiled": "yes"}}, "server.toml"), 1000)


# ------------------------------------------------------------------ UKF kernels
def _random_state(rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    q = rng.normal(size=4)
    return (rng.normal(size=3) * 0.2, q / np.linalg.norm(q), rng.normal(size=3),
            rng.normal(size=3) * 20.0, rng.normal(size=3) * 1e-6)


def _random_cov(rng: np.random.Generator) -> np.ndarray:
    m = np.linalg.qr(rng.normal(size=(15, 15)))[0]
    return m @ np.diag(10.0 ** rng.uniform(-8, -2, size=15)) @ m.T


def _pair(rng: np.random.Generator) -> tuple[Ukf, CompiledUkf]:
    p, q, v, w, te = _random_state(rng)
    cov = _random_cov(rng)
    acc = rng.normal(size=3).tolist()
    filters = (Ukf(UKF_CFG, ROBOT), CompiledUkf(UKF_CFG, ROBOT))
    for f in filters:
        f.set_state(0.0, p, q, v, w, te, cov)
        f.acc_ext = list(acc)
    return filters


def test_predict_kernel_matches_the_reference() -> None:
    rng = np.random.default_rng(7)
    for _ in range(20):
        a, b = _pair(rng)
        u = np.array([rng.uniform(0.0, 2.0e-2), *rng.normal(size=2) * 1e-6])
        dt = float(rng.uniform(1e-4, 2e-3))
        for _ in range(3):
            a.predict(dt, u)
            b.predict(dt, u)
        _close(b.x, a.x, "x")
        _close(b.q, a.q, "q")
        _close(b.P, a.P, "P")


def test_predict_kernel_on_the_ground_matches_the_reference() -> None:
    rng = np.random.default_rng(8)
    a, b = _pair(rng)
    for f in (a, b):
        f.x[0:3] = (0.0, 0.0, UKF_CFG.ground_z)
    u = np.array([1e-3, 0.0, 0.0])
    assert a._supported(u)
    a.predict(1e-3, u)
    b.predict(1e-3, u)
    _close(b.x, a.x, "x")
    _close(b.P, a.P, "P")


@pytest.mark.filterwarnings("ignore:invalid value encountered in cholesky_lo")
def test_predict_kernel_refuses_a_covariance_that_is_not_positive_definite() -> None:
    rng = np.random.default_rng(9)
    for f in _pair(rng):
        f.P[0, 0] = -1.0
        x0, p0 = f.x.copy(), f.P.copy()
        with pytest.raises(np.linalg.LinAlgError):
            f.predict(1e-3, np.zeros(3))
        assert np.array_equal(f.x, x0) and np.array_equal(f.P, p0)


def test_update_kernel_matches_the_reference() -> None:
    rng = np.random.default_rng(10)
    for _ in range(20):
        a, b = _pair(rng)
        p_meas = a.x[0:3] + rng.normal(size=3) * 1e-3
        q_meas = a.q + rng.normal(size=4) * 1e-2
        q_meas /= np.linalg.norm(q_meas)
        ra = a.update(p_meas, q_meas, gate=False)
        rb = b.update(p_meas, q_meas, gate=False)
        assert ra.accepted and rb.accepted
        assert math.isclose(rb.nis, ra.nis, rel_tol=RTOL)
        _close(b.x, a.x, "x")
        _close(b.q, a.q, "q")
        _close(b.P, a.P, "P")
        _close(np.array(b.acc_ext), np.array(a.acc_ext), "acc_ext")


def test_update_kernel_gates_as_the_reference() -> None:
    rng = np.random.default_rng(11)
    a, b = _pair(rng)
    far = a.x[0:3] + 1.0   # a metre off: far outside the gate
    ra, rb = a.update(far, a.q.copy()), b.update(far, b.q.copy())
    assert not ra.accepted and not rb.accepted
    assert math.isclose(rb.nis, ra.nis, rel_tol=RTOL)
    _close(b.x, a.x, "x unchanged")


def test_mean_propagation_kernel_matches_the_reference() -> None:
    rng = np.random.default_rng(12)
    for _ in range(10):
        a, b = _pair(rng)
        for k in range(4):   # inputs that change inside the propagated span
            u = (float(rng.uniform(0, 2e-2)), *(rng.normal(size=2) * 1e-6).tolist())
            for f in (a, b):
                f._inputs.append((k * 1.3e-3, u))
                f._updates_since_init = 100
        now = float(rng.uniform(1e-3, 8e-3))
        ea, eb = a.estimate(now), b.estimate(now)
        for key in ("p", "v", "q", "omega", "tau_ext", "f_ext"):
            _close(getattr(eb, key), getattr(ea, key), key)
        assert eb.healthy == ea.healthy


# ------------------------------------------------------------------ policy kernels
@pytest.mark.parametrize(("activation", "align"), [("tanh", True), ("tanh", False),
                                                   ("relu", True)])
def test_policy_kernel_matches_the_reference(activation: str, align: bool) -> None:
    rng = np.random.default_rng(13)
    ref = load_reference(REPO / "references" / "saccade.npz")
    art = synthetic_policy(ref, rng, hidden=32, activation=activation)
    a, b = PolicyRuntime(art, align=align), CompiledPolicyRuntime(art, align=align)
    ua, ub, wa, wb = [], [], [], []
    for _ in range(300):
        p, q, v, w, _ = _random_state(rng)
        t = float(rng.uniform(-0.5, ref.duration + 0.5))
        ua.append(a(p, v, q, w, t))
        ub.append(b(p, v, q, w, t, out=np.empty(3)))
        wa.append(a.omega_nn.copy())
        wb.append(b.omega_nn.copy())
        _close(b.q_nn, a.q_nn, "q_nn")
    _close(np.array(ub), np.array(ua), "u")
    _close(np.array(wb), np.array(wa), "omega_nn")


def test_policy_kernel_matches_the_reference_on_body_inputs() -> None:
    """An artifact trained without alignment: the body's q (expert hemisphere) and omega."""
    rng = np.random.default_rng(14)
    art = load_policy(REPO / "policies" / "saccade.npz") \
        if (REPO / "policies" / "saccade.npz").exists() else None
    ref = load_reference(REPO / "references" / "saccade.npz")
    base = art if art is not None else synthetic_policy(ref, rng, hidden=16)
    body = dataclasses.replace(base, aligned=False)
    a, b = PolicyRuntime(body), CompiledPolicyRuntime(body)
    assert a.body_inputs and b.body_inputs
    for _ in range(100):
        p, q, v, w, _ = _random_state(rng)
        t = float(rng.uniform(0.0, ref.duration))
        _close(b(p, v, q, w, t), a(p, v, q, w, t), "u")
        _close(b.omega_nn, a.omega_nn, "omega_nn")


@pytest.mark.parametrize("aligned", [True, False])
def test_policy_kernel_matches_the_reference_on_a_residual_network(aligned: bool) -> None:
    """A residual artifact: p, v about the nominal in, u_mpc added out (meta.residual)."""
    rng = np.random.default_rng(16)
    ref = load_reference(REPO / "references" / "saccade.npz")
    art = dataclasses.replace(synthetic_policy(ref, rng, hidden=16), aligned=aligned,
                              residual=True)
    a, b = PolicyRuntime(art), CompiledPolicyRuntime(art)
    # without alignment: the residual network is the plain one about the nominal
    plain = PolicyRuntime(dataclasses.replace(art, residual=False, aligned=True), align=False)
    raw = PolicyRuntime(dataclasses.replace(art, aligned=True), align=False)
    table = art.nominal_table
    for _ in range(200):
        p, q, v, w, _ = _random_state(rng)
        t = float(rng.uniform(-0.5, ref.duration + 0.5))
        _close(b(p, v, q, w, t), a(p, v, q, w, t), "u")
        nom = nominal_rows(table, art.dt, np.array([min(max(t, 0.0), ref.duration)]))[0]
        _close(raw(p, v, q, w, t), plain(p - nom[0:3], v - nom[3:6], q, w, t) + nom[6:9],
               "residual about the nominal")


def test_tanh_kernel_matches_numpy() -> None:
    rng = np.random.default_rng(15)
    x = np.concatenate((rng.normal(size=5000) * 5.0, np.logspace(-300, 2, 300),
                        -np.logspace(-300, 2, 300), [0.0, 19.0, 20.0, 21.0, 1e300, -1e300]))
    y = x.copy()
    control_kernels.tanh_inplace(y, y.size)
    ref = np.tanh(x)
    assert np.all(np.abs(y - ref) <= 1e-15 * np.abs(ref))   # a few ulp, as documented
    nan = np.array([math.nan])
    control_kernels.tanh_inplace(nan, 1)
    assert math.isnan(nan[0])


# ------------------------------------------------------------------ control chain kernels
class _Est:
    """The fields of an Estimate the controller reads."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.p, self.q, self.v, self.omega, _ = _random_state(rng)


def test_geometric_kernels_match_the_reference() -> None:
    rng = np.random.default_rng(16)
    cfg = load_controller_config().geometric
    f_max = load_actuators(REPO / "configs" / "actuators.toml")[0].f_max
    a = GeometricController(cfg, ROBOT, f_max)
    b = CompiledGeometricController(cfg, ROBOT, f_max)
    for k in range(300):
        est = _Est(rng)
        if k % 3 == 0:   # upright and slow: the unsaturated branch
            est.q = np.array([1.0, *(rng.normal(size=3) * 0.05)])
            est.q /= np.linalg.norm(est.q)
            est.omega *= 0.01
        xr = np.concatenate((est.p + rng.normal(size=3) * 0.01, rng.normal(size=3) * 0.1,
                             _random_state(rng)[1], rng.normal(size=3)))
        u_ref = np.array([ROBOT.weight * rng.uniform(0.5, 1.5), *rng.normal(size=2) * 1e-7])
        dt = float(rng.uniform(1e-3, 3e-3))
        if k % 5 == 4:
            ua, ub = a.recover(est, dt), b.recover(est, dt)
        else:
            ua, ub = a.track(est, xr, u_ref, dt), b.track(est, xr, u_ref, dt)
        _close(ub, ua, "u")
        _close(b.b3d, a.b3d, "b3d")
        assert math.isclose(b.tilt, a.tilt, rel_tol=RTOL, abs_tol=1e-300)
        assert b.saturated == a.saturated
        _close(np.array(b._i), np.array(a._i), "integral")
    a.reset()
    b.reset()
    assert b._i == a._i == [0.0, 0.0, 0.0] and not b._integ.any()


def test_tube_kernel_matches_the_reference() -> None:
    rng = np.random.default_rng(17)
    ref = load_reference(REPO / "references" / "saccade.npz")
    art = synthetic_policy(ref, rng, hidden=8, half_width_m=0.02)
    for cfg in (TubeConfig(exit_after_s=0.01),
                TubeConfig(exit_after_s=0.01, shallow_depth=1.5, shallow_exit_after_s=0.03),
                TubeConfig(exit_after_s=0.0, scale=2.0, ignore=("theta_z", "wz_nn"),
                           min_height=0.02, wait_liftoff=True)):
        a = TubeMonitor.from_artifact(cfg, art)
        b = CompiledTubeMonitor.from_artifact(cfg, art)
        assert isinstance(b, CompiledTubeMonitor)
        for k in range(400):
            t = float(rng.uniform(-0.2, ref.duration + 0.2))
            x = ref.x[min(int(max(t, 0.0) / ref.dt), len(ref.t) - 1)]
            p = x[0:3] + rng.normal(size=3) * 0.015
            q = x[6:10] + rng.normal(size=4) * 0.05
            q /= np.linalg.norm(q)
            w = rng.normal(size=3)
            sa = a.update(t, p, x[3:6], q, w, 1e-3 * k)
            sb = b.update(t, p, x[3:6], q, w, 1e-3 * k)
            assert (sb.inside, sb.exit, sb.violated, sb.excursions, sb.exits) == \
                (sa.inside, sa.exit, sa.violated, sa.excursions, sa.exits)
            assert sb.outside_s == sa.outside_s
            assert math.isclose(sb.margin, sa.margin, rel_tol=RTOL, abs_tol=1e-12)
        assert a.excursions > 0   # the draws left the tube now and then
        nan = b.update(1.0, np.full(3, math.nan), ref.x[0, 3:6], ref.x[0, 6:10],
                       np.zeros(3), 1.0)
        assert not nan.inside


def _table_bank() -> ActuatorBank:
    """Four table maps (one starting at 0 V, one with a flat top capped below v_max)."""
    vs = (0.0, 400.0, 800.0, 1200.0, 1600.0, 2000.0)
    maps = [ForceVoltageMap(kind="table", volts=vs, v_max=2000.0,
                            forces=tuple(k * 1e-3 * (v / 2000.0) ** 2 for v in vs))
            for k in (2.0, 2.2, 1.8, 2.5)]
    maps[3] = ForceVoltageMap(kind="table", volts=vs, v_max=2000.0,
                              forces=(0.0, 1e-4, 5e-4, 1.2e-3, 1.2e-3, 1.2e-3))
    return ActuatorBank((maps[0], maps[1], maps[2], maps[3]))


@pytest.mark.parametrize("table", [False, True])
@pytest.mark.parametrize("torque_priority", [True, False])
def test_allocation_kernel_matches_the_reference(table: bool, torque_priority: bool) -> None:
    rng = np.random.default_rng(18)
    bank = _table_bank() if table else load_actuators(REPO / "configs" / "actuators.toml")[0]
    a = AmplitudeAllocator(bank, ROBOT, torque_priority=torque_priority)
    b = CompiledAllocator(bank, ROBOT, torque_priority=torque_priority)
    fm = float(np.max(bank.f_max))
    for _ in range(500):
        u = np.array([rng.uniform(-0.5, 5.0) * fm, *rng.normal(size=2) * fm * 0.01])
        te = None if rng.uniform() < 0.3 else rng.normal(size=3) * 1e-6
        va, vb = a(u, te), b(u, te, out=np.empty(4))
        _close(vb, va, "volts")
        _close(b.forces, a.forces, "forces")
        assert (b.saturated, b.raised, b.lowered) == (a.saturated, a.raised, a.lowered)


@pytest.mark.parametrize("name", ["saccade", "flip"])
def test_reference_sample_kernel_matches_the_reference(name: str) -> None:
    rng = np.random.default_rng(19)
    art = load_reference(REPO / "references" / f"{name}.npz")
    a, b = ReferenceTrack(art, ROBOT), CompiledReferenceTrack(art, ROBOT)
    ts = np.concatenate((rng.uniform(-0.5, art.duration + 0.5, size=2000),
                         [0.0, art.dt * 0.5, art.duration, art.duration - 1e-9]))
    for t in ts:
        for ra, rb in zip(a.sample(float(t)), b.sample(float(t)), strict=True):
            _close(rb, ra, f"sample at {t}")
    # a quaternion sign flip between samples (the shortest-arc branch)
    flipped = dataclasses.replace(art, x=art.x.copy())
    flipped.x[1::2, 6:10] *= -1.0
    a, b = ReferenceTrack(flipped, ROBOT), CompiledReferenceTrack(flipped, ROBOT)
    for t in ts[:200]:
        _close(b.sample(float(t))[0], a.sample(float(t))[0], "shortest arc")


@pytest.mark.parametrize("aligned", [True, False])
def test_policy_kernel_matches_the_reference_on_an_anchored_network(aligned: bool) -> None:
    """An anchored artifact: u_mpc + K (z - x_mpc) added out as well (meta.anchored)."""
    rng = np.random.default_rng(17)
    ref = load_reference(REPO / "references" / "saccade.npz")
    art = synthetic_policy(ref, rng, hidden=16)
    k = rng.normal(size=(art.t.size, 3, 13)) * np.array([1e-2, 1e-5, 1e-5])[None, :, None]
    art = dataclasses.replace(art, aligned=aligned, residual=True, k_mpc=k)
    a, b = PolicyRuntime(art), CompiledPolicyRuntime(art)
    for _ in range(200):
        p, q, v, w, _ = _random_state(rng)
        t = float(rng.uniform(-0.5, ref.duration + 0.5))
        _close(b(p, v, q, w, t), a(p, v, q, w, t), "u")
