"""Build a FlightCore from the files a server config names."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from flight_server.control import (
    CPolicyConfig,
    load_controller_config,
)
from flight_server.core.config import core_config_from
from flight_server.core.flight import FlightCore
from flight_server.core.library import ArtifactSources
from flight_server.estimator import load_ukf_config
from flight_server.sync import PhaseLockConfig
from protocol import (
    Section,
    load_toml,
)
from robot_model import load_actuators, load_robot_params


def build_core(config_path: str | Path, *, policy_override: str | Path | None = None,
               feedback_rate_hz: int | None = None, c_policy: str | Path | None = None,
               c_policy_variant: str | None = None,
               compiled: bool | None = None) -> FlightCore:
    """Load every file a server config names and build the core.

    policy_override: a policy artifact to fly for its trajectory instead of the shipped one.
    feedback_rate_hz: overrides configs/controller.toml's [feedback].rate_hz.
    c_policy, c_policy_variant: override [core] c_policy and c_policy_variant (a path
    relative to the working directory; CPolicyConfig). A C library that is missing or was
    exported from another artifact than the one loaded is a ConfigError.
    compiled: overrides [core] compiled (the numba kernels, or the NumPy reference). The
    kernels are compiled, or loaded from their cache, while the core is built.
    """
    path = Path(config_path)
    root = Section(load_toml(path), str(path))
    paths = root.sub("paths")
    base = path.resolve().parent

    def rel(key: str, default: str) -> Path:
        return (base / paths.str(key, default)).resolve()

    robot = load_robot_params(rel("robot", "robot.toml"))
    bank, dac = load_actuators(rel("actuators", "actuators.toml"))
    ukf_cfg = load_ukf_config(rel("estimator", "estimator.toml"))
    ctrl = load_controller_config(rel("controller", "controller.toml"))
    rate = feedback_rate_hz if feedback_rate_hz is not None else ctrl.feedback_rate_hz
    cfg = core_config_from(root, rate, base)
    if c_policy is not None or c_policy_variant is not None:
        cfg = dataclasses.replace(cfg, c_policy=CPolicyConfig(
            Path(c_policy) if c_policy is not None else cfg.c_policy.path,
            c_policy_variant if c_policy_variant is not None else cfg.c_policy.variant))
    if compiled is not None:
        cfg = dataclasses.replace(cfg, compiled=compiled)
    srv = root.sub("server", default_empty=True)
    phase = PhaseLockConfig.from_section(srv.sub("phaselock", default_empty=True),
                                         dac.flap_frequency)
    sources = ArtifactSources(rel("references", "../references"), rel("policies", "../policies"),
                              None if policy_override is None else Path(policy_override))
    refs, pols = sources.load()
    core = FlightCore(cfg, robot, bank, dac, ukf_cfg, ctrl, phase, refs, pols)
    core.sources = sources
    return core


def warm_kernels() -> None:
    """Compile, or load from numba's on-disk cache, every kernel of the compiled path
    ([core] compiled). Building a compiled core does this itself; calling it once after an
    install moves the cold compile (tens of seconds) out of the first server start."""
    from flight_server.control import (  # start-up: numba loads only for the compiled path
        chain_kernels,
        kernels,
    )
    from flight_server.estimator import (  # start-up: numba loads only for the compiled path
        kernels as estimator_kernels,
    )
    kernels.warm()
    chain_kernels.warm()
    estimator_kernels.warm()
