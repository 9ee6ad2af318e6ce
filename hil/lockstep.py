"""Lockstep closed loop: the flight server's core against the emulator's core, virtual clock.

No sockets, no wall clock: the plant is advanced to each 1 kHz tick, its Vicon and DAC-sync
deliveries are handed to the server core at their delivery times, the server's DAC command
reaches the plant after a configured transit. The same code paths as the real processes run,
so a lockstep flight and a `hil run` flight differ only by the operating system's timing.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from flight_server.control import tube_coordinates
from flight_server.core import FlightCore, build_core
from plant_emulator import MocapDelivery, PlantCore, SyncDelivery, load_scenario
from protocol import REPO, PolicyArtifact, ReferenceArtifact
from robot_model import load_actuators, load_robot_params, quat_to_rotmat

DEFAULT_CONFIG = REPO / "configs" / "emulator.toml"


@dataclass(frozen=True)
class Step:
    """An operator request at core time t (s): cmd with args; `when_mode` delays it until the
    server is in that mode (then it is sent at the first tick at or after t)."""

    t: float
    cmd: str
    args: dict[str, Any] = field(default_factory=dict)
    when_mode: str | None = None


@dataclass
class LockstepResult:
    """t (N,) s, truth x (N, 13), server rows (one per tick), replies, plant summary."""

    t: np.ndarray
    x: np.ndarray
    rows: list[dict[str, Any]]
    replies: list[tuple[float, str, bool, Any]]
    plant: PlantCore
    core: FlightCore

    def column(self, key: str) -> np.ndarray:
        return np.asarray([r[key] for r in self.rows])

    def modes(self) -> list[str]:
        return [r["mode"] for r in self.rows]

    def t_mode_start(self, prefix: str) -> float | None:
        """Core time of the first tick in a mode whose name starts with prefix."""
        for r in self.rows:
            if r["mode"].startswith(prefix):
                return float(r["t"])
        return None


def make_pair(scenario: str = "nominal", seed: int = 0, *,
              config: Path = DEFAULT_CONFIG, x0: np.ndarray | None = None,
              policy_override: Path | None = None,
              feedback_rate_hz: int | None = None,
              core: FlightCore | None = None,
              rig_seed: int | None = None) -> tuple[FlightCore, PlantCore]:
    """A server core (from the config) and a plant core (scenario, seeded).

    rig_seed: member of the scenario's rig family (plant_emulator.rig), None for the rig as
    written. seed drives the disturbances and the sensor noise of that rig.
    """
    if core is None:
        core = build_core(config, policy_override=policy_override,
                          feedback_rate_hz=feedback_rate_hz)
    robot = load_robot_params(REPO / "configs" / "robot.toml")
    bank, dac = load_actuators(REPO / "configs" / "actuators.toml")
    sc = load_scenario(scenario, rig_seed=rig_seed)
    plant = PlantCore(robot, bank, dac, sc, np.random.default_rng(seed), x0=x0,
                      dac_key=core.cfg.dac_key)
    return core, plant


def run_lockstep(core: FlightCore, plant: PlantCore, steps: Sequence[Step], duration: float,
                 *, tick: float = 1e-3, command_transit: float = 1.5e-4,
                 stop: Callable[[FlightCore, PlantCore], bool] | None = None,
                 progress: Callable[[float], None] | None = None,
                 on_tick: Callable[[float, FlightCore, PlantCore], None] | None = None,
                 deliver: Callable[[MocapDelivery | SyncDelivery], bool] | None = None,
                 ) -> LockstepResult:
    """Fly for `duration` s of virtual time (or until `stop` returns True).

    on_tick(now, core, plant): called every tick after the plant reached `now` and before
    the server ticks (tests inject faults through it). deliver(d): when given, an output of
    the plant reaches the server only if it returns True (tests cut the mocap feed).
    """
    pending = sorted(steps, key=lambda s: s.t)
    n = round(duration / tick)
    ts = np.empty(n + 1)
    xs = np.empty((n + 1, 13))
    rows: list[dict[str, Any]] = []
    replies: list[tuple[float, str, bool, Any]] = []
    in_flight: list[tuple[float, bytes]] = []
    last = 0
    for k in range(n + 1):
        now = k * tick
        # commands in transit arrive before the plant reaches `now`; the outputs that fall
        # due on the way are kept (advance returns each output once)
        due: list[MocapDelivery | SyncDelivery] = []
        for t_arr, data in in_flight:
            due.extend(plant.advance(t_arr))
            plant.receive_command(data, t_arr)
        in_flight.clear()
        due.extend(plant.advance(now))
        for d in due:
            if deliver is not None and not deliver(d):
                continue
            if isinstance(d, MocapDelivery):
                core.on_mocap(d.data, d.deliver_at)
            elif isinstance(d, SyncDelivery):
                core.on_dac_sync(d.data, d.deliver_at)
        if on_tick is not None:
            on_tick(now, core, plant)
        ts[k] = now
        xs[k] = plant.x
        while pending and pending[0].t <= now and (
                pending[0].when_mode is None
                or str(core.modes.state).startswith(pending[0].when_mode)):
            s = pending.pop(0)
            ok, res = core.request(s.cmd, dict(s.args), now)
            replies.append((now, s.cmd, ok, res))
        out = core.tick(now)
        rows.append(out.record)
        if out.dac is not None:
            in_flight.append((now + command_transit, out.dac))
        last = k
        if progress is not None and k % 1000 == 0:
            progress(now)
        if stop is not None and stop(core, plant):
            break
    return LockstepResult(ts[: last + 1], xs[: last + 1], rows, replies, plant, core)


def synthetic_policy(ref: ReferenceArtifact, rng: np.random.Generator, *, hidden: int = 128,
                     thrust: float = 7.0e-3, half_width_m: float = 1.0e3,
                     activation: str = "tanh") -> PolicyArtifact:
    """A policy artifact with random weights on the timing of `ref` (for tests and benches).

    The MLP (14-hidden-hidden-3, weights ~ N(0, 1/fan_in)) outputs thrust (N) +- 1% and
    torques of ~1e-8 N m: it computes like a trained policy but barely moves the robot.
    The tube centre is the reference; its position half-width is half_width_m (m), every
    other component's is 1e3 (never left).
    """
    n = int(hidden)
    w = (rng.normal(size=(n, 14)) / math.sqrt(14.0), rng.normal(size=n) * 0.1,
         rng.normal(size=(n, n)) / math.sqrt(n), rng.normal(size=n) * 0.1,
         rng.normal(size=(3, n)) / math.sqrt(n), rng.normal(size=3) * 0.1)
    x = np.asarray(ref.x, dtype=float)
    xp = tube_coordinates(x[:, 0:3], x[:, 3:6], x[:, 6:10], x[:, 10:13])
    dxp = np.full(xp.shape[1], 1.0e3)
    dxp[0:3] = half_width_m
    return PolicyArtifact(
        name=ref.name, hidden=n, activation=activation, weights=w,
        in_mean=np.zeros(14), in_std=np.ones(14),
        out_mean=np.array([thrust, 0.0, 0.0]), out_std=np.array([0.01 * thrust, 1e-8, 1e-8]),
        dt=float(ref.dt), t=np.asarray(ref.t, dtype=float), x_mpc=x,
        u_mpc=np.asarray(ref.u, dtype=float), xp_mpc=xp, dxp=dxp,
        r1_mpc=quat_to_rotmat(x[:, 6:10])[:, :, 0],
        provenance={"synthetic": True, "note": "random weights, not trained"})
