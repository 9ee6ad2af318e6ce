"""The policy artifact the flight server loads, built from a trained network."""

from rtmpc.artifact.export import (
    DXP_FLOOR,
    ESTIMATE_MARGIN,
    LAG,
    base_half_widths,
    build_artifact,
    envelope_scale,
    envelope_scores,
    excursion_envelope,
    export_policy,
    lag_margin,
    monitor_half_widths,
    monitor_margins,
    package_versions,
    stored_excursions,
    unit_quaternions,
)

__all__ = [
    "DXP_FLOOR",
    "ESTIMATE_MARGIN",
    "LAG",
    "base_half_widths",
    "build_artifact",
    "envelope_scale",
    "envelope_scores",
    "excursion_envelope",
    "export_policy",
    "lag_margin",
    "monitor_half_widths",
    "monitor_margins",
    "package_versions",
    "stored_excursions",
    "unit_quaternions",
]
