"""Rigid-body parameters of the robot (Table S1), in SI units."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from protocol import CONFIG_DIR, ConfigError, Section, load_toml

DEFAULT_ROBOT_TOML = CONFIG_DIR / "robot.toml"


@dataclass(frozen=True)
class RobotParams:
    """Physical parameters.

    mass: kg. inertia: (Ixx, Iyy, Izz) in kg m^2 (principal axes = body axes).
    arm_x, arm_y: m, moment arms of the modules about body x and y.
    drag_translational: N s/m, F_drag = -c * (v - v_air) in the world frame.
    drag_rotational: N m s^2/rad^2, tau_drag = -c * omega * |omega| per body axis.
    gravity: m/s^2.
    """

    mass: float = 8.0e-4
    inertia: tuple[float, float, float] = (4.38e-8, 4.38e-8, 8.76e-8)
    arm_x: float = 0.015
    arm_y: float = 0.015
    drag_translational: float = 0.002
    drag_rotational: float = 6.0e-9
    gravity: float = 9.81

    @property
    def weight(self) -> float:
        """m g in N."""
        return self.mass * self.gravity

    @property
    def inertia_vec(self) -> np.ndarray:
        return np.asarray(self.inertia, dtype=float)

    def perturbed(self, mass_scale: float = 1.0, inertia_scale: float = 1.0,
                  arm_scale: float = 1.0) -> RobotParams:
        """A copy with scaled mass, inertia and arms (for plant perturbations)."""
        return replace(
            self,
            mass=self.mass * mass_scale,
            inertia=tuple(i * inertia_scale for i in self.inertia),  # type: ignore[arg-type]
            arm_x=self.arm_x * arm_scale,
            arm_y=self.arm_y * arm_scale,
        )


def robot_params_from_table(sec: Section) -> RobotParams:
    """Build RobotParams from a `[robot]` TOML table, validating every key."""
    sec.unknown_keys(["mass", "inertia", "arm_x", "arm_y", "drag_translational",
                      "drag_rotational", "gravity"])
    inertia = sec.floats("inertia", 3)
    for i, v in enumerate(inertia):
        if v <= 0:
            raise_cfg(sec, f"inertia[{i}]", v, "must be > 0")
    return RobotParams(
        mass=sec.float("mass", lo=0.0, lo_open=True, hi=1.0),
        inertia=(inertia[0], inertia[1], inertia[2]),
        arm_x=sec.float("arm_x", lo=0.0, lo_open=True, hi=1.0),
        arm_y=sec.float("arm_y", lo=0.0, lo_open=True, hi=1.0),
        drag_translational=sec.float("drag_translational", lo=0.0),
        drag_rotational=sec.float("drag_rotational", lo=0.0),
        gravity=sec.float("gravity", 9.81, lo=0.0, lo_open=True, hi=100.0),
    )


def raise_cfg(sec: Section, key: str, value: object, why: str) -> None:
    raise ConfigError(f"{sec.where}.{key}: {why}, got {value!r}")


def load_robot_params(path: str | Path = DEFAULT_ROBOT_TOML) -> RobotParams:
    """Load `[robot]` from a TOML file (default: configs/robot.toml)."""
    data = load_toml(path)
    return robot_params_from_table(Section(data, str(path)).sub("robot"))
