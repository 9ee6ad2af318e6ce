"""Settings of the flight core ([core] and [watchdogs] of a server config file)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from flight_server.control import C_POLICY_VARIANTS, CPolicyConfig
from flight_server.core.primitives import PrimitiveLimits
from flight_server.sync import FrameClockConfig
from protocol import (
    ConfigError,
    Section,
    load_optional_secret,
)

CONTROLLERS = ("nn", "baseline")


PREDICT_POLICY = ("translation", "all")
"""[core] predict_policy: what of the prediction the policy sees (CoreConfig.predict_policy)."""


@dataclass(frozen=True)
class CoreConfig:
    """Settings of the core ([core] and [watchdogs] of the server config; times in s).

    tick_hz: base rate. body: Vicon object name. actuation_delay: s from a DAC cycle start
    until its amplitude acts (amplifier + actuator response), used for the wrench the UKF
    is told. predict_ahead: s the controllers look ahead (a Smith predictor for a loop
    slower than the one they were tuned and trained on): every controller, the tube monitor
    and the reference act on the estimate carried from `now` to now + predict_ahead under the
    wrenches already sent and not yet acting (0: off, the default); a bring-up sets it to the
    identified actuator delay's excess over nominal's and raises actuation_delay by as much
    (docs/bringup.md). predict_policy: what of the prediction the MLP policy sees,
    "translation" (position and velocity predicted, attitude and body rate at the tick, the
    default: measured better, docs/bringup.md step 4) or "all"; the geometric controller
    always sees all of it. send_every_tick: send a command for the upcoming cycle on every
    tick (the DAC keeps the newest per cycle), else once per cycle at the last tick before
    its deadline.
    mocap_timeout: no accepted pose this long while flying -> RECOVERY; mocap_land_after:
    still none -> blind descent (earlier if the UKF stops coasting first, past its
    max_coast_s); mocap_kill_after: still none -> KILLED.
    geofence_min/max: m, world box. start_tolerance: m, how far from a trajectory's start
    the robot may rest for `fly` to be accepted. landed_height (m) and landed_speed (m/s,
    vertical): touchdown detection, held for landed_hold. default_controller: "nn" or "baseline".
    settle_timeout: s after a trajectory that ends on the ground without touchdown -> LAND.
    recovery_timeout: s in RECOVERY without recovering (upright, rates damped) -> KILLED: a
    robot that cannot be uprighted that long is tipped over, tangled or crashed.
    crash_height (m), crash_tilt_deg, crash_hold (s): a flying robot below crash_height and
    tilted beyond crash_tilt_deg for crash_hold lies tipped over: the drive is killed.
    hover_hold: s of hover reference generated at a time (renewed). frame_clock: the mocap
    stream's frame clock ([mocap], `flight_server.frameclock`). c_policy: the exported C
    policy flown instead of the NumPy runtime ([core] c_policy, c_policy_variant; off by
    default; flight_server.control.CPolicyConfig).
    compiled: run the UKF (prediction, update, mean propagation) and the policy runtime
    (reference axis, frame alignment, MLP) on their numba kernels
    (flight_server.estimator.CompiledUkf, flight_server.control.CompiledPolicyRuntime)
    instead of the NumPy reference ([core] compiled, on by default). The two agree to
    round-off (tests/flight_server/test_compiled.py: 1e-10 relative on lockstep flights);
    the kernels are compiled, or loaded from numba's on-disk cache, when the core is built,
    never during a tick.
    primitives: when a primitive may start from a hover (flight_server.core.primitives).
    queue_wait: s a queued primitive waits in the previous one's end hover for the robot to
    settle; not settled by then, the queue is cleared and the robot keeps hovering.
    dac_link_window (s), dac_link_min_applied (fraction): the DAC's own counters over the
    last dac_link_window saying it applied fewer than that fraction of its cycles (the rest
    missed: no command in time) abort a flight to the fallback (flight_server.core.watchdogs).
    operator_timeout: s without an operator request (a `heartbeat`, or any request but
    status, list and queue) after which a robot in TAKEOFF, HOVER or TRACKING lands (0: no
    operator watchdog).
    dac_key: the DAC link's key ([dac_link] secret, secret_file or secret_env;
    protocol.dac_auth), None for a plain link. Never shown.
    """

    tick_hz: float = 1000.0
    body: str = "robot"
    actuation_delay: float = 0.003
    predict_ahead: float = 0.0
    predict_policy: str = "translation"
    send_every_tick: bool = True
    mocap_timeout: float = 0.1
    mocap_land_after: float = 0.5
    mocap_kill_after: float = 2.0
    geofence_min: tuple[float, float, float] = (-1.0, -1.0, -0.05)
    geofence_max: tuple[float, float, float] = (1.0, 1.0, 1.5)
    start_tolerance: float = 0.03
    landed_height: float = 0.01
    landed_speed: float = 0.08
    landed_hold: float = 0.15
    default_controller: str = "nn"
    feedback_rate_hz: int = 1000
    settle_timeout: float = 2.0
    recovery_timeout: float = 3.0
    crash_height: float = 0.02
    crash_tilt_deg: float = 60.0
    crash_hold: float = 0.05
    frame_clock: FrameClockConfig = field(default_factory=FrameClockConfig)
    c_policy: CPolicyConfig = field(default_factory=CPolicyConfig)
    compiled: bool = True
    primitives: PrimitiveLimits = field(default_factory=PrimitiveLimits)
    queue_wait: float = 2.0
    dac_link_window: float = 0.1
    dac_link_min_applied: float = 0.5
    operator_timeout: float = 0.0
    dac_key: bytes | None = field(default=None, repr=False)

    @property
    def tick_period(self) -> float:
        return 1.0 / self.tick_hz


def _operator_timeout(wd: Section) -> float:
    """[watchdogs] operator_timeout_ms: 0 (off, the default) or 100 ms to 60 s, in s."""
    ms = wd.float("operator_timeout_ms", 0.0, lo=0.0, hi=60_000.0)
    if 0.0 < ms < 100.0:
        raise ConfigError(f"{wd.where}.operator_timeout_ms: 0 (off) or at least 100 ms, got "
                          f"{ms:g} (a heartbeat every few ms is no safer than a UDP loss)")
    return ms * 1e-3


def _frame_clock_config(root: Section) -> FrameClockConfig:
    """[mocap] of a server config file: the frame clock (`FrameClockConfig.from_section`)."""
    sec = root.sub("mocap", default_empty=True)
    sec.unknown_keys(["frame_clock", "frame_clock_window", "frame_clock_fit_every",
                      "frame_clock_min_frames", "frame_clock_reject_sigmas",
                      "frame_clock_reject_floor_ms", "frame_clock_max_correction_ms",
                      "frame_clock_relock_after"])
    try:
        return FrameClockConfig.from_section(sec)
    except ValueError as exc:
        raise ConfigError(f"{sec.where}: {exc}") from exc


def _c_policy_config(core: Section, base: Path | None) -> CPolicyConfig:
    """[core] c_policy (a path, relative to the config file's folder `base`; "" or absent:
    off) and c_policy_variant ("f32" or "q15")."""
    raw = core.str("c_policy", "")
    variant = core.str("c_policy_variant", "f32", choices=C_POLICY_VARIANTS)
    if not raw:
        return CPolicyConfig(None, variant)
    path = Path(raw)
    if not path.is_absolute() and base is not None:
        path = base / path
    return CPolicyConfig(path, variant)


def core_config_from(root: Section, feedback_rate_hz: int,
                     base: Path | None = None) -> CoreConfig:
    """[core] and [watchdogs] of a server config file (base: its folder, for relative
    paths; None: the working directory)."""
    core = root.sub("core", default_empty=True)
    core.unknown_keys(["body", "actuation_delay_ms", "predict_ahead_ms", "predict_policy",
                       "send_every_tick",
                       "start_tolerance_m",
                       "landed_height_m", "landed_speed_ms", "landed_hold_s",
                       "default_controller", "mocap_kill_after_ms", "recovery_timeout_s",
                       "c_policy", "c_policy_variant", "compiled", "primitive_clearance_m",
                       "primitive_min_height_m", "settle_hold_s", "settle_distance_m",
                       "settle_speed_ms", "settle_rate_rads", "queue_wait_s"])
    wd = root.sub("watchdogs", default_empty=True)
    wd.unknown_keys(["mocap_timeout_ms", "mocap_land_after_ms", "geofence_min",
                     "geofence_max", "dac_link_window_ms", "dac_link_min_applied",
                     "operator_timeout_ms"])
    srv = root.sub("server", default_empty=True)
    gmin = wd.floats("geofence_min", 3, [-1.0, -1.0, -0.05])
    gmax = wd.floats("geofence_max", 3, [1.0, 1.0, 1.5])
    if any(a >= b for a, b in zip(gmin, gmax, strict=True)):
        raise ConfigError(f"{wd.where}: geofence_min must be below geofence_max, got "
                          f"{gmin} and {gmax}")
    cfg = CoreConfig(
        tick_hz=srv.float("tick_hz", 1000.0, lo=100.0, hi=10000.0),
        body=core.str("body", "robot"),
        actuation_delay=core.float("actuation_delay_ms", 3.0, lo=0.0, hi=100.0) * 1e-3,
        predict_ahead=core.float("predict_ahead_ms", 0.0, lo=0.0, hi=50.0) * 1e-3,
        predict_policy=core.str("predict_policy", "translation",
                                choices=PREDICT_POLICY),
        send_every_tick=core.bool("send_every_tick", True),
        mocap_timeout=wd.float("mocap_timeout_ms", 100.0, lo=1.0) * 1e-3,
        mocap_land_after=wd.float("mocap_land_after_ms", 500.0, lo=1.0) * 1e-3,
        mocap_kill_after=core.float("mocap_kill_after_ms", 2000.0, lo=1.0) * 1e-3,
        geofence_min=(gmin[0], gmin[1], gmin[2]),
        geofence_max=(gmax[0], gmax[1], gmax[2]),
        start_tolerance=core.float("start_tolerance_m", 0.03, lo=0.0, hi=1.0),
        landed_height=core.float("landed_height_m", 0.01, lo=0.0, hi=0.2),
        landed_speed=core.float("landed_speed_ms", 0.08, lo=0.0, hi=1.0),
        landed_hold=core.float("landed_hold_s", 0.15, lo=0.0, hi=5.0),
        default_controller=core.str("default_controller", "nn", choices=CONTROLLERS),
        feedback_rate_hz=feedback_rate_hz,
        # assumed: the fallback uprights from any attitude in well under a second in the
        # lockstep tests; 3 s also covers a 2 s blind descent entered 0.1 s into an outage
        recovery_timeout=core.float("recovery_timeout_s", 3.0, lo=0.1, hi=60.0),
        frame_clock=_frame_clock_config(root),
        c_policy=_c_policy_config(core, base),
        compiled=core.bool("compiled", True),
        primitives=PrimitiveLimits(
            clearance=core.float("primitive_clearance_m", 0.05, lo=0.0, hi=1.0),
            min_height=core.float("primitive_min_height_m", 0.05, lo=0.0, hi=2.0),
            settle_hold=core.float("settle_hold_s", 0.5, lo=0.0, hi=10.0),
            settle_distance=core.float("settle_distance_m", 0.03, lo=0.0, hi=1.0),
            settle_speed=core.float("settle_speed_ms", 0.10, lo=0.0, hi=2.0),
            settle_rate=core.float("settle_rate_rads", 3.0, lo=0.0, hi=50.0)),
        queue_wait=core.float("queue_wait_s", 2.0, lo=0.0, hi=60.0),
        # assumed: a tenth of a second is 33 cycles at 330 Hz, enough to tell a failing link
        # from the few cycles a late tick costs (a quiet host misses ~1 in 1000); fewer than
        # half applied is a link that no longer carries the controller
        dac_link_window=wd.float("dac_link_window_ms", 100.0, lo=10.0, hi=5000.0) * 1e-3,
        dac_link_min_applied=wd.float("dac_link_min_applied", 0.5, lo=0.0, hi=1.0),
        operator_timeout=_operator_timeout(wd),
        dac_key=load_optional_secret(root, "dac_link", Path.cwd() if base is None else base),
    )
    if not cfg.mocap_timeout < cfg.mocap_land_after < cfg.mocap_kill_after:
        raise ConfigError(f"{wd.where}: need mocap_timeout < mocap_land_after < "
                          f"mocap_kill_after, got {cfg.mocap_timeout}, "
                          f"{cfg.mocap_land_after}, {cfg.mocap_kill_after} s")
    return cfg
