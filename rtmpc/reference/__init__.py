"""The safe reference generator: trajectory library, minimum snap, flatness,
flip optimisation, planning to artifacts, reference figures."""

from rtmpc.reference.figures import (
    plot_reference,
)
from rtmpc.reference.flatness import (
    FlatReference,
    flat_to_state,
    minimal_rotation,
)
from rtmpc.reference.flipopt import (
    FlipOptimizationError,
    FlipSolution,
    hover_state,
    optimize_flip,
)
from rtmpc.reference.library import (
    resolve_reference,
)
from rtmpc.reference.minsnap import (
    SNAP,
    STOP_ORDERS,
    PiecewisePoly,
    min_snap,
)
from rtmpc.reference.planner import (
    DT,
    TAU_Z_TOL,
    PlannedReference,
    build_reference,
    file_hash,
    plan_file,
    plan_named,
    reference_stats,
    write_reference,
)
from rtmpc.reference.trajectories import (
    KINDS,
    LIBRARY_DIR,
    PLANES,
    FlipSpec,
    SegmentSpec,
    TrajectorySpec,
    WaypointSpec,
    library_names,
    library_path,
    load_library_trajectory,
    load_trajectory,
    parse_trajectory,
    policy_names,
)

__all__ = [
    "DT",
    "KINDS",
    "LIBRARY_DIR",
    "PLANES",
    "SNAP",
    "STOP_ORDERS",
    "TAU_Z_TOL",
    "FlatReference",
    "FlipOptimizationError",
    "FlipSolution",
    "FlipSpec",
    "PiecewisePoly",
    "PlannedReference",
    "SegmentSpec",
    "TrajectorySpec",
    "WaypointSpec",
    "build_reference",
    "file_hash",
    "flat_to_state",
    "hover_state",
    "library_names",
    "library_path",
    "load_library_trajectory",
    "load_trajectory",
    "min_snap",
    "minimal_rotation",
    "optimize_flip",
    "parse_trajectory",
    "plan_file",
    "plan_named",
    "plot_reference",
    "policy_names",
    "reference_stats",
    "resolve_reference",
    "write_reference",
]
