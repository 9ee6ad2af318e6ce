"""The policy artifact the flight server loads, built from a trained network."""

from rtmpc.artifact.export import (
    DXP_FLOOR,
    ESTIMATE_MARGIN,
    LAG,
    build_artifact,
    export_policy,
    lag_margin,
    monitor_half_widths,
    monitor_margins,
    package_versions,
    unit_quaternions,
)

__all__ = [
    "DXP_FLOOR",
    "ESTIMATE_MARGIN",
    "LAG",
    "build_artifact",
    "export_policy",
    "lag_margin",
    "monitor_half_widths",
    "monitor_margins",
    "package_versions",
    "unit_quaternions",
]
