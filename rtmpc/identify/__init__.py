"""Identification of a rig from its own flight logs: poses and commands only, no truth.

`load_flight` reads what a server log holds (rtmpc.identify.data), `fit` fits the rig's
parameters (rtmpc.identify.fit), `write` turns them into a scenario file and its intervals
(rtmpc.identify.report). `rtmpc identify` runs the three.
"""

from rtmpc.identify.data import FlightData, IdentifyError, Run, load_flight
from rtmpc.identify.fit import NAMES, Fit, fit
from rtmpc.identify.report import (
    NOT_IDENTIFIABLE,
    companion,
    rig_values,
    scenario_toml,
    server_core,
    server_core_for,
    table,
    untrusted,
    write,
)

__all__ = [
    "NAMES",
    "NOT_IDENTIFIABLE",
    "Fit",
    "FlightData",
    "IdentifyError",
    "Run",
    "companion",
    "fit",
    "load_flight",
    "rig_values",
    "scenario_toml",
    "server_core",
    "server_core_for",
    "table",
    "untrusted",
    "write",
]
