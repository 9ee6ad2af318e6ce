"""Constraint sets of the RTMPC (Methods): X_mpc, U_mpc and the tightened X_ref, U_ref.

X is a box on position, a bound on speed |v| and a bound on body rate |omega|; U is the
actuator wrench polytope of robot_model.limits.input_polytope (module forces between f_min
and f_max). X_ref is X_mpc shrunk by the margins of configs/rtmpc.toml (walls and ceiling;
the floor is the ground the robot rests on), U_ref the polytope with module forces in
[f_min_fraction, f_max_fraction] f_max. A reference outside X_ref / U_ref is refused with
`ReferenceViolation`, naming the time and the bound.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from protocol import CONFIG_DIR, ConfigError, Section, load_toml
from robot_model import RobotParams, input_polytope, load_actuators, unit_force_matrix

DEFAULT_RTMPC_TOML = CONFIG_DIR / "rtmpc.toml"


class ReferenceViolation(ValueError):
    """A reference leaves X_ref or U_ref; the message names the time and the bound."""


@dataclass(frozen=True)
class ArenaConfig:
    """Flight volume p_min, p_max (m, world); ground dwell and thrust spin-up (s)."""

    p_min: tuple[float, float, float] = (-0.5, -0.5, 0.0)
    p_max: tuple[float, float, float] = (0.5, 0.5, 1.0)
    ground_dwell: float = 0.3
    spinup: float = 0.2


@dataclass(frozen=True)
class SetsConfig:
    """Limits and margins: speed (m/s), rates (deg/s), margins (m, m/s, deg/s), fractions."""

    speed_max: float = 3.5
    rate_max_dps: float = 3000.0
    u_mpc_fmax_fraction: float = 1.0
    wall_margin: float = 0.05
    speed_margin: float = 0.5
    rate_margin_dps: float = 500.0
    u_ref_fmax_fraction: float = 0.85
    u_ref_fmin_fraction: float = 0.03


@dataclass(frozen=True)
class RtmpcConfig:
    arena: ArenaConfig
    sets: SetsConfig


def load_rtmpc_config(path: str | Path = DEFAULT_RTMPC_TOML) -> RtmpcConfig:
    """Read [arena] and [sets] of configs/rtmpc.toml (other sections are left to their owners)."""
    root = Section(load_toml(path), str(path))
    a = root.sub("arena")
    a.unknown_keys(["p_min", "p_max", "ground_dwell", "spinup"])
    p_min = a.floats("p_min", 3)
    p_max = a.floats("p_max", 3)
    for i in range(3):
        if p_max[i] <= p_min[i]:
            raise ConfigError(f"{a.where}.p_max[{i}]: must exceed p_min[{i}], got {p_max[i]!r}")
    if p_min[2] > 0.0:
        raise ConfigError(f"{a.where}.p_min[2]: the ground (z = 0) must be inside, "
                          f"got {p_min[2]!r}")
    arena = ArenaConfig(
        p_min=(p_min[0], p_min[1], p_min[2]), p_max=(p_max[0], p_max[1], p_max[2]),
        ground_dwell=a.float("ground_dwell", lo=0.0, hi=10.0),
        spinup=a.float("spinup", lo=0.0, hi=10.0),
    )
    if arena.spinup > arena.ground_dwell:
        raise ConfigError(f"{a.where}.spinup: must be <= ground_dwell, got {arena.spinup!r}")
    s = root.sub("sets")
    s.unknown_keys(["speed_max", "rate_max_dps", "u_mpc_fmax_fraction", "wall_margin",
                    "speed_margin", "rate_margin_dps", "u_ref_fmax_fraction",
                    "u_ref_fmin_fraction"])
    sets = SetsConfig(
        speed_max=s.float("speed_max", lo=0.0, lo_open=True, hi=100.0),
        rate_max_dps=s.float("rate_max_dps", lo=0.0, lo_open=True, hi=1e5),
        u_mpc_fmax_fraction=s.float("u_mpc_fmax_fraction", lo=0.0, lo_open=True, hi=1.0),
        wall_margin=s.float("wall_margin", lo=0.0, hi=1.0),
        speed_margin=s.float("speed_margin", lo=0.0),
        rate_margin_dps=s.float("rate_margin_dps", lo=0.0),
        u_ref_fmax_fraction=s.float("u_ref_fmax_fraction", lo=0.0, lo_open=True, hi=1.0),
        u_ref_fmin_fraction=s.float("u_ref_fmin_fraction", lo=0.0, hi=1.0),
    )
    if sets.speed_margin >= sets.speed_max:
        raise ConfigError(f"{s.where}.speed_margin: must be < speed_max, "
                          f"got {sets.speed_margin!r}")
    if sets.rate_margin_dps >= sets.rate_max_dps:
        raise ConfigError(f"{s.where}.rate_margin_dps: must be < rate_max_dps, "
                          f"got {sets.rate_margin_dps!r}")
    if sets.u_ref_fmax_fraction > sets.u_mpc_fmax_fraction:
        raise ConfigError(f"{s.where}.u_ref_fmax_fraction: U_ref must lie inside U_mpc, "
                          f"got {sets.u_ref_fmax_fraction!r} > u_mpc_fmax_fraction")
    if sets.u_ref_fmin_fraction >= sets.u_ref_fmax_fraction:
        raise ConfigError(f"{s.where}.u_ref_fmin_fraction: must be < u_ref_fmax_fraction, "
                          f"got {sets.u_ref_fmin_fraction!r}")
    for i in range(3):
        if p_max[i] - p_min[i] <= 2 * sets.wall_margin:
            raise ConfigError(f"{s.where}.wall_margin: leaves no room on axis {i}, "
                              f"got {sets.wall_margin!r}")
    return RtmpcConfig(arena=arena, sets=sets)


@dataclass(frozen=True)
class StateSet:
    """p_min <= p <= p_max (m), |v| <= speed_max (m/s), |omega| <= rate_max (rad/s)."""

    name: str
    p_min: tuple[float, float, float]
    p_max: tuple[float, float, float]
    speed_max: float
    rate_max: float

    def violations(self, t: np.ndarray, x: np.ndarray) -> list[str]:
        """Messages for the first breach of each bound (empty if x (T, 13) is inside)."""
        out: list[str] = []
        axes = "xyz"
        for i in range(3):
            for side, bad, bound in (("min", x[:, i] < self.p_min[i] - 1e-9, self.p_min[i]),
                                     ("max", x[:, i] > self.p_max[i] + 1e-9, self.p_max[i])):
                if np.any(bad):
                    k = int(np.argmax(bad))
                    out.append(f"{self.name}: position {axes[i]} = {x[k, i]:.4f} m beyond "
                               f"p_{side}[{i}] = {bound:.4f} m at t = {t[k]:.3f} s")
        speed = np.linalg.norm(x[:, 3:6], axis=1)
        if np.any(speed > self.speed_max + 1e-9):
            k = int(np.argmax(speed > self.speed_max + 1e-9))
            out.append(f"{self.name}: speed {speed[k]:.3f} m/s > speed_max = "
                       f"{self.speed_max:.3f} m/s at t = {t[k]:.3f} s")
        rate = np.linalg.norm(x[:, 10:13], axis=1)
        if np.any(rate > self.rate_max + 1e-9):
            k = int(np.argmax(rate > self.rate_max + 1e-9))
            out.append(f"{self.name}: body rate {math.degrees(rate[k]):.1f} deg/s > rate_max = "
                       f"{math.degrees(self.rate_max):.1f} deg/s at t = {t[k]:.3f} s")
        return out


@dataclass(frozen=True)
class InputSet:
    """G u <= h: module forces f = M u within [f_min, f_max] (N, per module)."""

    name: str
    G: np.ndarray
    h: np.ndarray
    f_min: np.ndarray
    f_max: np.ndarray
    arm_x: float
    arm_y: float

    def unit_forces(self, u: np.ndarray) -> np.ndarray:
        """Module forces (..., 4) in N of u (..., 3)."""
        return np.asarray(u, dtype=float) @ unit_force_matrix(self.arm_x, self.arm_y).T

    def violations(self, t: np.ndarray, u: np.ndarray) -> list[str]:
        f = self.unit_forces(u)
        out: list[str] = []
        for i in range(4):
            for side, bad, bound in (("f_min", f[:, i] < self.f_min[i] - 1e-12, self.f_min[i]),
                                     ("f_max", f[:, i] > self.f_max[i] + 1e-12, self.f_max[i])):
                if np.any(bad):
                    k = int(np.argmax(bad))
                    out.append(f"{self.name}: module {i + 1} force {f[k, i] * 1e3:.3f} mN beyond "
                               f"{side} = {bound * 1e3:.3f} mN at t = {t[k]:.3f} s "
                               f"(u = [{u[k, 0]:.3e} N, {u[k, 1]:.3e}, {u[k, 2]:.3e} N m])")
        return out


@dataclass(frozen=True)
class ConstraintSets:
    x_mpc: StateSet
    u_mpc: InputSet
    x_ref: StateSet
    u_ref: InputSet


@dataclass(frozen=True)
class TrajectoryLimits:
    """Per-trajectory tightening of X_ref (None = the default of configs/rtmpc.toml)."""

    speed_max: float | None = None      # m/s
    rate_max_dps: float | None = None   # deg/s


def _polytope(name: str, params: RobotParams, f_min: np.ndarray, f_max: np.ndarray) -> InputSet:
    g, h = input_polytope(params.arm_x, params.arm_y, f_max, f_min)
    return InputSet(name=name, G=g, h=h, f_min=f_min, f_max=f_max,
                    arm_x=params.arm_x, arm_y=params.arm_y)


def build_sets(cfg: RtmpcConfig, params: RobotParams, f_max_cal: np.ndarray,
               limits: TrajectoryLimits | None = None) -> ConstraintSets:
    """X_mpc, U_mpc from the arena, limits and calibration f_max (4,) N; X_ref, U_ref tightened."""
    s, a = cfg.sets, cfg.arena
    fmax = np.asarray(f_max_cal, dtype=float)
    x_mpc = StateSet("X_mpc", a.p_min, a.p_max, s.speed_max, math.radians(s.rate_max_dps))
    m = s.wall_margin
    ref_speed = s.speed_max - s.speed_margin
    ref_rate_dps = s.rate_max_dps - s.rate_margin_dps
    if limits is not None:
        if limits.speed_max is not None:
            if limits.speed_max > ref_speed:
                raise ConfigError(f"limits.speed_max: may only tighten X_ref "
                                  f"(<= {ref_speed} m/s), got {limits.speed_max!r}")
            ref_speed = limits.speed_max
        if limits.rate_max_dps is not None:
            if limits.rate_max_dps > ref_rate_dps:
                raise ConfigError(f"limits.rate_max_dps: may only tighten X_ref "
                                  f"(<= {ref_rate_dps} deg/s), got {limits.rate_max_dps!r}")
            ref_rate_dps = limits.rate_max_dps
    x_ref = StateSet(
        "X_ref",
        (a.p_min[0] + m, a.p_min[1] + m, a.p_min[2]),
        (a.p_max[0] - m, a.p_max[1] - m, a.p_max[2] - m),
        ref_speed, math.radians(ref_rate_dps),
    )
    u_mpc = _polytope("U_mpc", params, np.zeros(4), s.u_mpc_fmax_fraction * fmax)
    u_ref = _polytope("U_ref", params, s.u_ref_fmin_fraction * fmax,
                      s.u_ref_fmax_fraction * fmax)
    return ConstraintSets(x_mpc=x_mpc, u_mpc=u_mpc, x_ref=x_ref, u_ref=u_ref)


def default_sets(params: RobotParams, limits: TrajectoryLimits | None = None,
                 rtmpc_toml: str | Path = DEFAULT_RTMPC_TOML) -> ConstraintSets:
    """Sets from configs/rtmpc.toml and the calibration of configs/actuators.toml."""
    bank, _ = load_actuators()
    return build_sets(load_rtmpc_config(rtmpc_toml), params, bank.f_max, limits)


def check_reference(name: str, t: np.ndarray, x: np.ndarray, u: np.ndarray,
                    sets: ConstraintSets, airborne: np.ndarray | None = None) -> None:
    """Raise ReferenceViolation if x leaves X_ref or (airborne samples of) u leaves U_ref.

    t (T,) s, x (T, 13), u (T, 3); airborne (T,) bool: U_ref's lower force margin applies in
    flight only (on the ground the thrust spins up from zero); U_mpc is checked everywhere.
    """
    msgs = sets.x_ref.violations(t, x)
    mask = np.ones(len(t), dtype=bool) if airborne is None else np.asarray(airborne, bool)
    msgs += sets.u_ref.violations(t[mask], u[mask])
    msgs += sets.u_mpc.violations(t, u)
    if msgs:
        raise ReferenceViolation(f"reference {name!r} refused: " + "; ".join(msgs))
