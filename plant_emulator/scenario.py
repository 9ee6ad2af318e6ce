"""Scenarios: every imperfection of the simulated rig, one TOML file each (configs/scenarios/).

A scenario file may start with `extends = "nominal"` (a name in the same folder or a path
relative to the file); its tables are merged key by key over the parent's. After merging every
key below is required, so each value of a flown scenario stands in a file with its reason.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from itertools import pairwise
from pathlib import Path
from typing import Any

from plant_emulator.actuation import (
    ActuatorScenario,
    AmplifierScenario,
    DacScenario,
    RippleScenario,
)
from plant_emulator.actuation.wing_drive import WingDriveScenario
from plant_emulator.body import GroundScenario
from plant_emulator.body.blade_element import BladeScenario
from plant_emulator.environment import (
    AeroScenario,
    DisturbanceScenario,
    TetherScenario,
    WindScenario,
)
from plant_emulator.faults import Fault, fault_from_dict
from plant_emulator.rig import RigDraw, RigFamily, draw_rig, family_from_dict
from plant_emulator.sensors import ViconScenario
from protocol import CONFIG_DIR, ConfigError, Section, load_toml

DEFAULT_SCENARIOS_DIR = CONFIG_DIR / "scenarios"


PLANT_MODELS = ("averaged", "wing_resolved")
"""`[plant] model`: the cycle-averaged plant (default) or the wing-resolved one."""


@dataclass(frozen=True)
class PlantScenario:
    """Perturbation of the true plant against Table S1 (scale factors) and the plant model
    (one of PLANT_MODELS)."""

    mass_scale: float
    inertia_scale: float
    arm_scale: float
    model: str = "averaged"


@dataclass(frozen=True)
class WingScenario:
    """`[wing]`: the wing-resolved plant's drive and stroke, and its wings and airframe."""

    drive: WingDriveScenario
    blade: BladeScenario


@dataclass(frozen=True)
class Scenario:
    """Every imperfection of one scenario. substep: physics step (s). faults: the schedule
    of [[fault]] tables (plant_emulator.faults). family: the scenario's `[rig]` table
    (plant_emulator.rig). rig: the member drawn from it, None for the rig as written."""

    name: str
    description: str
    substep: float
    actuator: ActuatorScenario
    dac: DacScenario
    vicon: ViconScenario
    disturbance: DisturbanceScenario
    wind: WindScenario
    plant: PlantScenario
    ground: GroundScenario
    tether: TetherScenario
    aero: AeroScenario
    ripple: RippleScenario
    amplifier: AmplifierScenario
    faults: tuple[Fault, ...] = ()
    family: RigFamily = field(default_factory=RigFamily)
    rig: RigDraw | None = None
    wing: WingScenario | None = None


def _merge(base: dict[str, Any], over: dict[str, Any], path: tuple[str, ...] = ()
           ) -> dict[str, Any]:
    """`over` merged key by key into `base`. A rig variation (`rig.SECTION.KEY`) is replaced
    whole, so a child scenario can change its kind."""
    out = dict(base)
    for k, v in over.items():
        atomic = len(path) == 2 and path[0] == "rig"
        if isinstance(v, dict) and isinstance(out.get(k), dict) and not atomic:
            out[k] = _merge(out[k], v, (*path, k))
        else:
            out[k] = v
    return out


def _resolve(name_or_path: str, base_dir: Path) -> Path:
    """The file of a scenario name or path: a path (a `.toml` suffix or a `/`) relative to
    `base_dir`; a bare name as `base_dir/NAME.toml`, or as the shipped
    configs/scenarios/NAME.toml when no file of that name is in `base_dir` (so a scenario
    written anywhere can say `extends = "nominal"`)."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or "/" in name_or_path:
        return p if p.is_absolute() else (base_dir / p)
    beside = base_dir / f"{name_or_path}.toml"
    shipped = DEFAULT_SCENARIOS_DIR / f"{name_or_path}.toml"
    return shipped if not beside.exists() and shipped.exists() else beside


def _toml_value(v: object) -> str:
    if isinstance(v, str):
        return json.dumps(v)   # a TOML basic string is a JSON string
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, (tuple, list)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML value for {v!r}")


def write_derived(path: Path, base: str, name: str, description: str,
                  tables: dict[str, dict[str, object]] | None = None,
                  faults: Sequence[dict[str, object]] = ()) -> Path:
    """Write a scenario file at `path` that extends `base` (a shipped scenario's name, or a
    file's path, written absolute so the new file may lie anywhere) with the keys of
    `tables` ({section: {key: value}}) and the [[fault]] tables `faults`; returns `path`."""
    named = not (base.endswith(".toml") or "/" in base)
    lines = [f"extends = {_toml_value(base if named else str(Path(base).resolve()))}",
             f"name = {_toml_value(name)}", f"description = {_toml_value(description)}"]
    for section, keys in (tables or {}).items():
        lines += [f"[{section}]", *(f"{k} = {_toml_value(v)}" for k, v in keys.items())]
    for fault in faults:
        lines += ["[[fault]]", *(f"{k} = {_toml_value(v)}" for k, v in fault.items())]
    path.write_text("\n".join(lines) + "\n")
    return path


def _load_merged(path: Path, seen: tuple[Path, ...] = ()) -> dict[str, Any]:
    path = path.resolve()
    if path in seen:
        chain = " -> ".join(str(s.name) for s in (*seen, path))
        raise ConfigError(f"{path}: circular extends: {chain}")
    data = load_toml(path)
    parent = data.pop("extends", None)
    if parent is None:
        return data
    if not isinstance(parent, str):
        raise ConfigError(f"{path}.extends: expected a scenario name, got {parent!r}")
    base = _load_merged(_resolve(parent, path.parent), (*seen, path))
    base.pop("name", None)
    base.pop("description", None)
    return _merge(base, data)


def _probability(sec: Section, key: str) -> float:
    return sec.float(key, lo=0.0, hi=1.0)


def _three(sec: Section, key: str, lo: float | None = None) -> tuple[float, float, float]:
    v = sec.floats(key, 3, lo=lo)
    return (v[0], v[1], v[2])


def scenario_from_dict(data: dict[str, Any], where: str, rig_seed: int | None = None
                       ) -> Scenario:
    """Validate a merged scenario table. Errors name the key and value.

    rig_seed: draw that member of the table's `[rig]` family (None: the table as written).
    """
    family = family_from_dict(data.get("rig"), f"{where}.rig")
    rig: RigDraw | None = None
    if rig_seed is not None:
        data, rig = draw_rig(data, family, rig_seed, where)
        where = f"{where} (rig seed {rig_seed})"
    root = Section(data, where)
    root.unknown_keys(["name", "description", "sim", "actuator", "dac", "vicon", "disturbance",
                       "wind", "plant", "ground", "tether", "aero", "ripple", "amplifier",
                       "fault", "rig", "wing"])
    sim = root.sub("sim")
    sim.unknown_keys(["substep"])
    a = root.sub("actuator")
    a.unknown_keys(["cutoff_hz", "delay", "mapping_error"])
    me = a.floats("mapping_error", 4, lo=-0.9, hi=2.0)
    d = root.sub("dac")
    d.unknown_keys(["clock_offset", "drift_ppm", "sync_latency", "sync_jitter",
                    "watchdog_timeout", "watchdog_ramp", "max_lead_cycles"])
    v = root.sub("vicon")
    v.unknown_keys(["rate_hz", "latency", "jitter", "burst_rate", "burst_duration",
                    "burst_spacing", "drop", "duplicate", "duplicate_delay", "reorder",
                    "reorder_delay", "position_noise", "attitude_noise", "object_name",
                    "second_body", "second_body_position", "second_body_first", "frame_start"])
    di = root.sub("disturbance")
    di.unknown_keys(["force_sigma", "force_max", "torque_sigma", "torque_max"])
    w = root.sub("wind")
    w.unknown_keys(["speed", "azimuth_deg", "elevation_deg", "gust_std", "gust_tau"])
    pl = root.sub("plant")
    pl.unknown_keys(["mass_scale", "inertia_scale", "arm_scale", "model"])
    g = root.sub("ground")
    g.unknown_keys(["friction", "foot_radius", "crash_speed", "crash_tilt_deg", "arena_min",
                    "arena_max", "settle_time", "rest_drag_area"])
    te = root.sub("tether")
    te.unknown_keys(["enabled", "anchor", "length", "linear_density", "attach",
                     "bend_stiffness", "taut_stiffness", "drag", "snag_rate", "snag_force",
                     "snag_duration", "wrap_probability", "wrap_duration", "wrap_lever",
                     "wrap_lift_loss"])
    ae = root.sub("aero")
    ae.unknown_keys(["downwash_loss", "downwash_speed", "downwash_tau", "ground_radius",
                     "wing_height", "ground_max_gain", "rate_damping",
                     "rate_lift_sensitivity"])
    ri = root.sub("ripple")
    ri.unknown_keys(["lift_2f", "lateral_1f", "wing_height"])
    am = root.sub("amplifier")
    am.unknown_keys(["dac_bits", "gain_error", "offset"])
    ge = am.floats("gain_error", 4, lo=-0.5, hi=0.5)
    go = am.floats("offset", 4, lo=-100.0, hi=100.0)
    raw_faults = data.get("fault", [])
    if not isinstance(raw_faults, list):
        raise ConfigError(f"{where}.fault: expected an array of tables [[fault]], got "
                          f"{raw_faults!r}")
    faults = tuple(fault_from_dict(f, f"{where}.fault[{i}]") for i, f in enumerate(raw_faults))
    sc = Scenario(
        name=root.str("name"),
        description=root.str("description", ""),
        substep=sim.float("substep", lo=1e-5, hi=0.002),
        actuator=ActuatorScenario(
            cutoff_hz=a.float("cutoff_hz", lo=1.0, hi=1.0e4),
            delay=a.float("delay", lo=0.0, hi=0.1),
            mapping_error=(me[0], me[1], me[2], me[3]),
        ),
        dac=DacScenario(
            clock_offset=d.float("clock_offset", lo=0.0),
            drift_ppm=d.float("drift_ppm", lo=-1000.0, hi=1000.0),
            sync_latency=d.float("sync_latency", lo=0.0, hi=0.1),
            sync_jitter=d.float("sync_jitter", lo=0.0, hi=0.01),
            watchdog_timeout=d.float("watchdog_timeout", lo=0.001, lo_open=False, hi=10.0),
            watchdog_ramp=d.float("watchdog_ramp", lo=0.0, hi=10.0),
            max_lead_cycles=d.int("max_lead_cycles", lo=1, hi=100000),
        ),
        vicon=ViconScenario(
            rate_hz=v.float("rate_hz", lo=1.0, hi=5000.0),
            latency=v.float("latency", lo=0.0, hi=1.0),
            jitter=v.float("jitter", lo=0.0, hi=0.01),
            burst_rate=v.float("burst_rate", lo=0.0, hi=100.0),
            burst_duration=v.float("burst_duration", lo=0.0, hi=1.0),
            burst_spacing=v.float("burst_spacing", lo=0.0, hi=0.01),
            drop=_probability(v, "drop"),
            duplicate=_probability(v, "duplicate"),
            duplicate_delay=v.float("duplicate_delay", lo=0.0, hi=0.1),
            reorder=_probability(v, "reorder"),
            reorder_delay=v.float("reorder_delay", lo=0.0, hi=0.1),
            position_noise=v.float("position_noise", lo=0.0, hi=0.1),
            attitude_noise=v.float("attitude_noise", lo=0.0, hi=0.5),
            object_name=v.str("object_name"),
            second_body=v.str("second_body"),
            second_body_position=_three(v, "second_body_position"),
            second_body_first=v.bool("second_body_first"),
            frame_start=v.int("frame_start", lo=0, hi=2**31),
        ),
        disturbance=DisturbanceScenario(
            force_sigma=_three(di, "force_sigma", lo=0.0),
            force_max=_three(di, "force_max", lo=0.0),
            torque_sigma=_three(di, "torque_sigma", lo=0.0),
            torque_max=_three(di, "torque_max", lo=0.0),
        ),
        wind=WindScenario(
            speed=w.float("speed", lo=0.0, hi=20.0),
            azimuth_deg=w.float("azimuth_deg", lo=-360.0, hi=360.0),
            elevation_deg=w.float("elevation_deg", lo=-90.0, hi=90.0),
            gust_std=w.float("gust_std", lo=0.0, hi=10.0),
            gust_tau=w.float("gust_tau", lo=1e-3, hi=100.0),
        ),
        plant=PlantScenario(
            mass_scale=pl.float("mass_scale", lo=0.5, hi=2.0),
            inertia_scale=pl.float("inertia_scale", lo=0.5, hi=2.0),
            arm_scale=pl.float("arm_scale", lo=0.5, hi=2.0),
            model=pl.str("model", "averaged", choices=PLANT_MODELS),
        ),
        ground=GroundScenario(
            friction=g.float("friction", lo=0.0, hi=5.0),
            foot_radius=g.float("foot_radius", lo=0.0, hi=0.1),
            crash_speed=g.float("crash_speed", lo=0.0, lo_open=True, hi=100.0),
            crash_tilt_deg=g.float("crash_tilt_deg", lo=0.0, lo_open=True, hi=180.0),
            arena_min=_three(g, "arena_min"),
            arena_max=_three(g, "arena_max"),
            settle_time=g.float("settle_time", 0.03, lo=1e-4, hi=10.0),
            rest_drag_area=g.float("rest_drag_area", 5.7e-4, lo=0.0, hi=1e-2),
        ),
        tether=TetherScenario(
            enabled=te.bool("enabled"),
            anchor=_three(te, "anchor"),
            length=te.float("length", lo=0.01, hi=20.0),
            linear_density=te.float("linear_density", lo=0.0, hi=1e-3),
            attach=_three(te, "attach"),
            bend_stiffness=te.float("bend_stiffness", lo=0.0, hi=1e-3),
            taut_stiffness=te.float("taut_stiffness", lo=0.0, hi=1e4),
            drag=te.float("drag", lo=0.0, hi=0.1),
            snag_rate=te.float("snag_rate", lo=0.0, hi=100.0),
            snag_force=te.float("snag_force", lo=0.0, hi=0.1),
            snag_duration=te.float("snag_duration", lo=0.0, hi=10.0),
            wrap_probability=_probability(te, "wrap_probability"),
            wrap_duration=te.float("wrap_duration", lo=0.0, hi=100.0),
            wrap_lever=te.float("wrap_lever", lo=0.0, hi=0.1),
            wrap_lift_loss=_probability(te, "wrap_lift_loss"),
        ),
        aero=AeroScenario(
            downwash_loss=ae.float("downwash_loss", lo=0.0, hi=0.5),
            downwash_speed=ae.float("downwash_speed", lo=0.0, lo_open=True, hi=20.0),
            downwash_tau=ae.float("downwash_tau", lo=0.0, hi=10.0),
            ground_radius=ae.float("ground_radius", lo=0.0, hi=0.5),
            wing_height=ae.float("wing_height", lo=0.001, hi=0.5),
            ground_max_gain=ae.float("ground_max_gain", lo=1.0, hi=2.0),
            rate_damping=_three(ae, "rate_damping", lo=0.0),
            rate_lift_sensitivity=ae.float("rate_lift_sensitivity", lo=0.0, hi=10.0),
        ),
        ripple=RippleScenario(
            lift_2f=ri.float("lift_2f", lo=0.0, hi=5.0),
            lateral_1f=ri.float("lateral_1f", lo=0.0, hi=50.0),
            wing_height=ri.float("wing_height", lo=-0.1, hi=0.1),
        ),
        amplifier=AmplifierScenario(
            dac_bits=am.int("dac_bits", lo=0, hi=32),
            gain_error=(ge[0], ge[1], ge[2], ge[3]),
            offset=(go[0], go[1], go[2], go[3]),
        ),
        faults=faults,
        family=family,
        rig=rig,
        wing=_wing(root) if root.has("wing") else None,
    )
    if sc.plant.model == "wing_resolved":
        if sc.wing is None:
            raise ConfigError(f"{where}: [plant] model = \"wing_resolved\" needs a [wing] table")
        if sc.wing.drive.drive_delay < sc.substep:
            raise ConfigError(f"{where}.wing.drive_delay: must be >= sim.substep "
                              f"({sc.substep}) so a latch never acts in the past, got "
                              f"{sc.wing.drive.drive_delay}")
    if any(lo >= hi for lo, hi in zip(sc.ground.arena_min, sc.ground.arena_max, strict=True)):
        raise ConfigError(f"{where}.ground: arena_min must be below arena_max, got "
                          f"{sc.ground.arena_min} / {sc.ground.arena_max}")
    if sc.ground.arena_min[2] > 0.0:
        raise ConfigError(f"{where}.ground.arena_min: z must be <= 0 (the floor), got "
                          f"{sc.ground.arena_min[2]}")
    if sc.vicon.latency < 4.0 * sc.vicon.jitter:
        raise ConfigError(f"{where}.vicon: latency {sc.vicon.latency} must be at least 4 x "
                          f"jitter {sc.vicon.jitter} (frames cannot leave before capture)")
    return sc


def _wing(root: Section) -> WingScenario:
    """The `[wing]` table (every key required but the ablation knobs, which default to the
    physics)."""
    w = root.sub("wing")
    w.unknown_keys(["latch_phase_deg", "drive_delay", "slew_rate", "resonance_hz",
                    "damping_ratio", "stroke_per_volt", "stroke_gain_error", "air_density",
                    "wing_area", "gyration_radius", "pitch_stiffness", "pitch_lever",
                    "max_pitch_deg", "wing_height", "body_drag_area", "inflow_normal",
                    "inflow_in_plane", "rate_inflow", "gain_volts", "gain_factor"])
    ge = w.floats("stroke_gain_error", 4, lo=-0.5, hi=0.5)
    gv = w.floats("gain_volts", default=[], lo=0.0, hi=1e4)
    gf = w.floats("gain_factor", len(gv), default=[], lo=0.0, hi=10.0)
    if any(b <= a for a, b in pairwise(gv)):
        raise ConfigError(f"{w.where}.gain_volts: must be ascending, got {list(gv)}")
    return WingScenario(
        drive=WingDriveScenario(
            latch_phase_deg=w.float("latch_phase_deg", lo=0.0, hi=360.0),
            drive_delay=w.float("drive_delay", lo=0.0, hi=0.01),
            slew_rate=w.float("slew_rate", lo=1e3, hi=1e12),
            resonance_hz=w.float("resonance_hz", lo=10.0, hi=5000.0),
            damping_ratio=w.float("damping_ratio", lo=0.01, hi=2.0),
            stroke_per_volt=w.float("stroke_per_volt", lo=0.0, hi=0.01),
            stroke_gain_error=(ge[0], ge[1], ge[2], ge[3]),
            gain_volts=gv,
            gain_factor=gf,
        ),
        blade=BladeScenario(
            air_density=w.float("air_density", lo=0.1, hi=10.0),
            wing_area=w.float("wing_area", lo=1e-7, lo_open=True, hi=1e-2),
            gyration_radius=w.float("gyration_radius", lo=1e-4, hi=0.1),
            pitch_stiffness=w.float("pitch_stiffness", lo=1e-9, lo_open=True, hi=1.0),
            pitch_lever=w.float("pitch_lever", lo=0.0, hi=0.05),
            max_pitch_deg=w.float("max_pitch_deg", lo=1.0, hi=89.0),
            wing_height=w.float("wing_height", lo=-0.1, hi=0.1),
            body_drag_area=w.float("body_drag_area", lo=0.0, hi=0.1),
            # ablation factors, optional (1: the physics)
            inflow_normal=w.float("inflow_normal", 1.0, lo=0.0, hi=1.0),
            inflow_in_plane=w.float("inflow_in_plane", 1.0, lo=0.0, hi=1.0),
            rate_inflow=w.float("rate_inflow", 1.0, lo=0.0, hi=1.0),
        ),
    )


def load_scenario(name_or_path: str, scenarios_dir: Path = DEFAULT_SCENARIOS_DIR,
                  rig_seed: int | None = None) -> Scenario:
    """Load a scenario by name (a file in `scenarios_dir`) or by path, resolving `extends`.

    rig_seed: one member of the scenario's rig family (plant_emulator.rig), None for the
    rig as written.
    """
    path = _resolve(name_or_path, Path(scenarios_dir))
    data = _load_merged(path)
    return scenario_from_dict(data, str(path), rig_seed)
