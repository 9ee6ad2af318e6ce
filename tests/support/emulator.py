"""Shared helpers of the emulator tests (lockstep driving of PlantCore, no sockets); no tests."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from plant_emulator import PlantCore, Scenario, load_scenario
from protocol import FLAG_ENABLE, DacCommand, encode_dac_command
from robot_model import load_actuators, load_robot_params

ROBOT = load_robot_params()
BANK, DACP = load_actuators()


def scenario(base: str = "ideal", **tables: Any) -> Scenario:
    """A shipped scenario with some fields of its sub-tables replaced, e.g.
    scenario("ideal", actuator={"delay": 0.003}, substep=1e-4)."""
    sc = load_scenario(base)
    changes: dict[str, Any] = {}
    for key, val in tables.items():
        if isinstance(val, dict):
            changes[key] = dataclasses.replace(getattr(sc, key), **val)
        else:
            changes[key] = val
    return dataclasses.replace(sc, **changes)


def make_core(sc: Scenario, x0: np.ndarray | None = None, seed: int = 0,
              t0: float = 0.0) -> PlantCore:
    return PlantCore(ROBOT, BANK, DACP, sc, np.random.default_rng(seed), x0=x0, t0=t0)


def airborne(z: float = 0.5, v: tuple[float, float, float] = (0.0, 0.0, 0.0),
             q: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)) -> np.ndarray:
    x = np.zeros(13)
    x[2] = z
    x[3:6] = v
    x[6:10] = q
    return x


class Driver:
    """Sends one command per call for the DAC's next cycle (lockstep, white-box)."""

    def __init__(self, core: PlantCore) -> None:
        self.core = core
        self.seq = 0

    def command(self, amps: np.ndarray, now: float, flags: int = FLAG_ENABLE,
                cycle: int | None = None) -> None:
        self.seq += 1
        k = self.core.dac.k_next if cycle is None else cycle
        a = [float(v) for v in amps]
        self.core.receive_command(
            encode_dac_command(DacCommand(self.seq, k, (a[0], a[1], a[2], a[3]), flags)), now)

    def hold(self, amps: np.ndarray, until: float, dt: float = 1e-3) -> list[Any]:
        """Command `amps` every dt until `until`; returns every output."""
        out: list[Any] = []
        t = self.core.t
        while t < until - 1e-12:
            self.command(amps, t)
            t = min(until, t + dt)
            out.extend(self.core.advance(t))
        return out


def volts_for(forces: np.ndarray) -> np.ndarray:
    """Calibration voltages (V) for unit forces (N)."""
    return BANK.voltages(np.asarray(forces, dtype=float))
