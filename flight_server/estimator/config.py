"""Configuration of the UKF (configs/estimator.toml) and its error-state layout.

Error state X = [p, e, v, omega, tau_ext] (15): position (m, world), the MRP e of the attitude
relative to a reference quaternion, velocity (m/s, world), body rate (rad/s, body) and
external torque (N m, body). The slices EP, EE, EV, EW and ET pick its parts. N_ERR is
its dimension and N_SIGMA = 2 N_ERR + 1 the number of sigma points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from protocol import CONFIG_DIR, Section, load_toml

DEFAULT_ESTIMATOR_TOML = CONFIG_DIR / "estimator.toml"

N_ERR = 15
N_SIGMA = 2 * N_ERR + 1
# error-state slices
EP = slice(0, 3)
EE = slice(3, 6)
EV = slice(6, 9)
EW = slice(9, 12)
ET = slice(12, 15)


@dataclass(frozen=True)
class UkfConfig:
    """Tuning of the filter (configs/estimator.toml).

    alpha, beta, kappa: Merwe sigma-point parameters. latency_s: mocap latency (s).
    max_dt_s: longest prediction step (s). q_*: continuous process-noise densities per
    second: position m^2, attitude MRP^2, velocity (m/s)^2, angular velocity (rad/s)^2,
    tau_ext (N m)^2. r_position_std (m), r_attitude_std (rad): measurement noise.
    init_*: initial standard deviations (m, rad, m/s, rad/s, N m). nis_threshold: gate on the
    6-dof NIS. inflate_after: after that many gated poses in a row, the attitude, velocity
    rate and tau_ext variances are widened by inflate_*_std (rad, m/s, rad/s, N m) and the
    pose retried,
    so a sudden unmodelled motion (a tether snag, a 1000 deg/s tumble) is followed instead
    of gated. max_consecutive_gated: re-initialize after that many. max_coast_s (s),
    warmup_updates, max_position_std (m): health. max_abs_position (m), quat_norm_tol,
    max_future_s (s), max_queue: plausibility. ground_contact, ground_z (m),
    ground_margin (m): ground support in the model. force_gain (1/s): bandwidth of the
    external-force estimate (0: none); max_accel_ext (m/s^2): its bound, as an acceleration.
    """

    alpha: float = 1.0
    beta: float = 2.0
    kappa: float = 0.0
    latency_s: float = 0.003
    max_dt_s: float = 0.002
    q_position: float = 1.0e-8
    q_attitude: float = 1.0e-6
    q_velocity: float = 0.02
    q_angular_velocity: float = 5.0
    q_tau_ext: float = 2.0e-12
    r_position_std: float = 2.0e-4
    r_attitude_std: float = 5.2e-3
    init_position_std: float = 1.0e-3
    init_attitude_std: float = 0.02
    init_velocity_std: float = 0.5
    init_angular_velocity_std: float = 5.0
    init_tau_ext_std: float = 5.0e-6
    nis_threshold: float = 22.46
    max_consecutive_gated: int = 20
    inflate_after: int = 2
    inflate_attitude_std: float = 0.05
    inflate_velocity_std: float = 0.3
    inflate_angular_velocity_std: float = 15.0
    inflate_tau_ext_std: float = 1.0e-5
    max_coast_s: float = 0.3
    warmup_updates: int = 10
    max_position_std: float = 0.5
    max_abs_position: float = 10.0
    quat_norm_tol: float = 1.0e-3
    max_future_s: float = 0.1
    max_queue: int = 32
    ground_contact: bool = True
    ground_z: float = 0.0
    ground_margin: float = 0.005
    force_gain: float = 0.0
    max_accel_ext: float = 6.0

    def q_density(self) -> np.ndarray:
        """Diagonal of the continuous process noise (15,)."""
        return np.repeat([self.q_position, self.q_attitude, self.q_velocity,
                          self.q_angular_velocity, self.q_tau_ext], 3)

    def r_matrix(self) -> np.ndarray:
        """R_ukf (6, 6): position (m^2) and MRP (attitude std / 4)^2."""
        return np.diag(np.repeat([self.r_position_std**2,
                                  (self.r_attitude_std / 4.0) ** 2], 3))

    def p0_diag(self) -> np.ndarray:
        """Initial covariance diagonal (15,)."""
        return np.repeat([self.init_position_std, self.init_attitude_std / 4.0,
                          self.init_velocity_std, self.init_angular_velocity_std,
                          self.init_tau_ext_std], 3) ** 2


def ukf_config_from_table(sec: Section) -> UkfConfig:
    """Build UkfConfig from the `[ukf]` table, validating every key."""
    sec.unknown_keys(["alpha", "beta", "kappa", "latency_s", "max_dt_s", "process_noise",
                      "measurement", "init", "gate", "health", "plausibility", "ground",
                      "external_force"])
    qn = sec.sub("process_noise")
    qn.unknown_keys(["position", "attitude", "velocity", "angular_velocity", "tau_ext"])
    me = sec.sub("measurement")
    me.unknown_keys(["position_std_m", "attitude_std_rad"])
    ini = sec.sub("init")
    ini.unknown_keys(["position_std_m", "attitude_std_rad", "velocity_std_ms",
                      "angular_velocity_std_rads", "tau_ext_std_nm"])
    ga = sec.sub("gate")
    ga.unknown_keys(["nis_threshold", "max_consecutive_gated", "inflate_after",
                     "inflate_attitude_std_rad", "inflate_velocity_std_ms",
                     "inflate_angular_velocity_std_rads", "inflate_tau_ext_std_nm"])
    he = sec.sub("health")
    he.unknown_keys(["max_coast_s", "warmup_updates", "max_position_std_m"])
    pl = sec.sub("plausibility")
    pl.unknown_keys(["max_abs_position_m", "quat_norm_tol", "max_future_s", "max_queue"])
    gr = sec.sub("ground")
    gr.unknown_keys(["contact", "z", "margin"])
    fe = sec.sub("external_force", default_empty=True)
    fe.unknown_keys(["gain_per_s", "max_accel_ms2"])
    return UkfConfig(
        alpha=sec.float("alpha", lo=0.0, lo_open=True, hi=1.0),
        beta=sec.float("beta", lo=0.0),
        kappa=sec.float("kappa", lo=-float(N_ERR) + 1e-9),
        latency_s=sec.float("latency_s", lo=0.0, hi=0.1),
        max_dt_s=sec.float("max_dt_s", lo=1e-5, hi=0.01),
        q_position=_pos(qn, "position"),
        q_attitude=_pos(qn, "attitude"),
        q_velocity=_pos(qn, "velocity"),
        q_angular_velocity=_pos(qn, "angular_velocity"),
        q_tau_ext=_pos(qn, "tau_ext"),
        r_position_std=_pos(me, "position_std_m"),
        r_attitude_std=_pos(me, "attitude_std_rad"),
        init_position_std=_pos(ini, "position_std_m"),
        init_attitude_std=ini.float("attitude_std_rad", lo=0.0, lo_open=True, hi=math.pi),
        init_velocity_std=_pos(ini, "velocity_std_ms"),
        init_angular_velocity_std=_pos(ini, "angular_velocity_std_rads"),
        init_tau_ext_std=_pos(ini, "tau_ext_std_nm"),
        nis_threshold=_pos(ga, "nis_threshold"),
        max_consecutive_gated=ga.int("max_consecutive_gated", lo=1),
        inflate_after=ga.int("inflate_after", 2, lo=1),
        inflate_attitude_std=ga.float("inflate_attitude_std_rad", 0.05, lo=0.0),
        inflate_velocity_std=ga.float("inflate_velocity_std_ms", 0.3, lo=0.0),
        inflate_angular_velocity_std=ga.float("inflate_angular_velocity_std_rads", 15.0,
                                              lo=0.0),
        inflate_tau_ext_std=ga.float("inflate_tau_ext_std_nm", 1.0e-5, lo=0.0),
        max_coast_s=_pos(he, "max_coast_s"),
        warmup_updates=he.int("warmup_updates", lo=0),
        max_position_std=_pos(he, "max_position_std_m"),
        max_abs_position=_pos(pl, "max_abs_position_m"),
        quat_norm_tol=pl.float("quat_norm_tol", lo=0.0, lo_open=True, hi=0.5),
        max_future_s=pl.float("max_future_s", lo=0.0),
        max_queue=pl.int("max_queue", lo=1),
        ground_contact=gr.bool("contact"),
        ground_z=gr.float("z"),
        ground_margin=gr.float("margin", lo=0.0),
        force_gain=fe.float("gain_per_s", 0.0, lo=0.0, hi=100.0),
        max_accel_ext=fe.float("max_accel_ms2", 6.0, lo=0.0, lo_open=True, hi=20.0),
    )


def _pos(sec: Section, key: str) -> float:
    return sec.float(key, lo=0.0, lo_open=True)


def load_ukf_config(path: str | Path = DEFAULT_ESTIMATOR_TOML) -> UkfConfig:
    """Load `[ukf]` from a TOML file (default configs/estimator.toml)."""
    return ukf_config_from_table(Section(load_toml(path), str(path)).sub("ukf"))
