"""The RTMPC problem: the robot's dynamics in CasADi and the constraint sets."""

from rtmpc.problem.casadi_model import (
    casadi_dynamics,
    casadi_rk4,
)
from rtmpc.problem.sets import (
    DEFAULT_RTMPC_TOML,
    ArenaConfig,
    ConstraintSets,
    InputSet,
    ReferenceViolation,
    RtmpcConfig,
    SetsConfig,
    StateSet,
    TrajectoryLimits,
    build_sets,
    check_reference,
    default_sets,
    load_rtmpc_config,
)

__all__ = [
    "DEFAULT_RTMPC_TOML",
    "ArenaConfig",
    "ConstraintSets",
    "InputSet",
    "ReferenceViolation",
    "RtmpcConfig",
    "SetsConfig",
    "StateSet",
    "TrajectoryLimits",
    "build_sets",
    "casadi_dynamics",
    "casadi_rk4",
    "check_reference",
    "default_sets",
    "load_rtmpc_config",
]
