"""The floor and the arena: contact, friction, settling and the crash judge."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class GroundScenario:
    """Floor (z = 0) and arena.

    friction: Coulomb coefficient. foot_radius (m): lever of the legs; the legs hold the
    attitude while |tau| <= N * foot_radius. crash_speed (m/s): touchdown speed above which the
    impact is a crash; crash_tilt_deg: touchdown tilt above which it is a crash. arena_min,
    arena_max (m): leaving this box is a crash. settle_time (s): a robot resting on its legs
    with a tilt below crash_tilt_deg settles flat with this time constant (gravity tips it onto
    all four feet).
    """

    friction: float
    foot_radius: float
    crash_speed: float
    crash_tilt_deg: float
    arena_min: tuple[float, float, float]
    arena_max: tuple[float, float, float]
    settle_time: float = 0.03
