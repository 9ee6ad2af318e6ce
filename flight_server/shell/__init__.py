"""The flight server process: asyncio loop, 1 kHz scheduler, sockets, control
port, flight log and live view."""

from flight_server.shell.controlport import (
    LOOPBACK,
    MIN_SECRET,
    Address,
    ControlConfig,
    ControlPort,
    ControlServer,
    ControlStats,
    Handler,
    TokenBucket,
    is_loopback,
    jsonable,
    load_secret,
    parse_address,
)
from flight_server.shell.scheduler import (
    Scheduler,
    SchedulerConfig,
    TickStats,
    next_deadline,
)
from flight_server.shell.service import (
    CONTROL_GUARD,
    CONTROL_READ_GUARD,
    CONTROL_READS_PER_TICK,
    HORIZON_MARGIN,
    INPUT_GUARD,
    SERVER_KEYS,
    CoreLike,
    FlightService,
    ServiceConfig,
    TickOutputLike,
    mode_name,
)
from flight_server.shell.telemetry import (
    LiveView,
    TelemetryConfig,
)

__all__ = [
    "CONTROL_GUARD",
    "CONTROL_READS_PER_TICK",
    "CONTROL_READ_GUARD",
    "HORIZON_MARGIN",
    "INPUT_GUARD",
    "LOOPBACK",
    "MIN_SECRET",
    "SERVER_KEYS",
    "Address",
    "ControlConfig",
    "ControlPort",
    "ControlServer",
    "ControlStats",
    "CoreLike",
    "FlightService",
    "Handler",
    "LiveView",
    "Scheduler",
    "SchedulerConfig",
    "ServiceConfig",
    "TelemetryConfig",
    "TickOutputLike",
    "TickStats",
    "TokenBucket",
    "is_loopback",
    "jsonable",
    "load_secret",
    "mode_name",
    "next_deadline",
    "parse_address",
]
