"""The flight core: one 1 kHz tick over explicit state (sans-I/O), its modes, watchdogs
and reports, and its construction from config files."""

from flight_server.core.build import (
    build_core,
    warm_kernels,
)
from flight_server.core.commands import DacSender
from flight_server.core.config import (
    CONTROLLERS,
    CoreConfig,
    core_config_from,
)
from flight_server.core.flight import (
    READ_HORIZON_MAX_S,
    FlightCore,
    TickOutput,
)
from flight_server.core.library import (
    ArtifactSources,
    load_artifacts,
)
from flight_server.core.modes import (
    FLYING,
    FLYING_NAMES,
    OPERATOR_EVENTS,
    TABLE,
    Conditions,
    Event,
    Guard,
    Mode,
    ModeMachine,
    ModeState,
    Transition,
    transition,
)
from flight_server.core.primitives import (
    Plan,
    Primitive,
    PrimitiveLibrary,
    PrimitiveLimits,
    airborne_part,
    handover_refusal,
    outside_fence,
    split_names,
    unsettled,
)
from flight_server.core.report import (
    anchor_status,
    dac_status,
    estimate_status,
    floor_tilt_status,
    latency_status,
    library_list,
    mocap_status,
    queue_status,
    tick_record,
)
from flight_server.core.requests import FlyRequest, parse_fly
from flight_server.core.watchdogs import (
    RaiseEvent,
    Watchdogs,
)

__all__ = [
    "CONTROLLERS",
    "FLYING",
    "FLYING_NAMES",
    "OPERATOR_EVENTS",
    "READ_HORIZON_MAX_S",
    "TABLE",
    "ArtifactSources",
    "Conditions",
    "CoreConfig",
    "DacSender",
    "Event",
    "FlightCore",
    "FlyRequest",
    "Guard",
    "Mode",
    "ModeMachine",
    "ModeState",
    "Plan",
    "Primitive",
    "PrimitiveLibrary",
    "PrimitiveLimits",
    "RaiseEvent",
    "TickOutput",
    "Transition",
    "Watchdogs",
    "airborne_part",
    "anchor_status",
    "build_core",
    "core_config_from",
    "dac_status",
    "estimate_status",
    "floor_tilt_status",
    "handover_refusal",
    "latency_status",
    "library_list",
    "load_artifacts",
    "mocap_status",
    "outside_fence",
    "parse_fly",
    "queue_status",
    "split_names",
    "tick_record",
    "transition",
    "unsettled",
    "warm_kernels",
]
