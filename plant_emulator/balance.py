"""A force balance on the emulated robot: what a lab measures to calibrate its f2v maps.

The body is held level at rest in still air; each commanded amplitude is latched at a cycle
start on all four modules and held, and each module's lift is averaged over whole wingbeats
once the stroke has settled. The amplitude goes through the scenario's amplifier chain (gain
and offset errors, DAC quantisation) as on the rig, so the calibration absorbs them as a real
balance does. The wing-resolved plant's lift comes out of its drive and blade elements
(plant_emulator.actuation.wing_drive, plant_emulator.body.blade_element); the averaged
plant's is its true map (the calibration scaled by 1 + mapping_error). Cycle-mean lift only:
the ripple within a wingbeat and the inflow of a moving body are the flight's, not the
balance's.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from plant_emulator.actuation.amplifier import AmplifierChain
from plant_emulator.actuation.wing_drive import WingActuators
from plant_emulator.body.blade_element import BladeElementModel
from plant_emulator.scenario import Scenario
from robot_model import ActuatorBank, DacParams

SETTLE_CYCLES = 30
"""Wingbeats after the latch before the average: the stroke's transient (quality factor 2.5
at 350 Hz) has decayed to ~1e-5 by then."""
MEAN_CYCLES = 10
"""Wingbeats averaged."""
DEFAULT_VOLTS = (0.0, 500.0, 600.0, 700.0, 800.0, 900.0, 1000.0, 1100.0, 1200.0, 1300.0,
                 1400.0, 1500.0, 1600.0, 1700.0, 1800.0, 1900.0)
"""Commanded amplitudes (V) of a calibration: the modules' range, 100 V apart above the
threshold."""


def balance_lifts(sc: Scenario, bank: ActuatorBank, dac: DacParams,
                  volts: Sequence[float] = DEFAULT_VOLTS) -> np.ndarray:
    """Cycle-mean lift (N) of each module at each commanded amplitude: (len(volts), 4)."""
    chain = AmplifierChain(sc.amplifier, dac.amplifier_gain, dac.dac_full_scale)
    out = np.zeros((len(volts), 4))
    for k, v in enumerate(volts):
        applied = chain.voltages([float(v)] * 4)
        if sc.wing is None:
            errors = 1.0 + np.asarray(sc.actuator.mapping_error, dtype=float)
            out[k] = bank.forces(np.asarray(applied, dtype=float)) * errors
        else:
            out[k] = _wing_lifts(sc, dac.flap_frequency, applied)
    return out


def _wing_lifts(sc: Scenario, freq: float, applied: Sequence[float]) -> np.ndarray:
    """The wing-resolved modules' cycle-mean lifts (4, N) at actuator voltages `applied`."""
    assert sc.wing is not None
    period = 1.0 / freq
    dt = 0.5 * sc.substep   # the stroke grid the plant integrates on
    wa = WingActuators(sc.wing.drive, freq, lambda t: t, 0.0, dt)
    blades = BladeElementModel(sc.wing.blade, 0.015, 0.015)
    x = [0.0] * 13
    x[6] = 1.0            # level, at rest
    still = [0.0, 0.0, 0.0]
    wa.schedule(0.0, list(applied), True)
    t_a = SETTLE_CYCLES * period
    n = round((SETTLE_CYCLES + MEAN_CYCLES) * period / dt)
    acc = np.zeros(4)
    count = 0
    for _ in range(n):
        rates = wa.step()
        if wa.t > t_a + 1e-12:
            acc += blades.wrench(rates, x, still, [1.0, 1.0, 1.0, 1.0])[2]
            count += 1
    return acc / count


def calibration_toml(volts: Sequence[float], lifts: np.ndarray, bank: ActuatorBank,
                     dac: DacParams, source: str) -> str:
    """An actuators TOML (configs/actuators.toml's layout) whose maps are the balance's
    tables: each module's lifts made non-decreasing (a balance's noise-free curve already
    is), its v_max the configured one. source: what was measured, for the header."""
    lines = [f"# Actuator calibration measured on a force balance: {source}.",
             "# Each module's cycle-mean lift at each commanded amplitude (hil balance;",
             "# plant_emulator.balance). The DAC and v_max are configs/actuators.toml's.",
             "", "[dac]", f"flap_frequency = {dac.flap_frequency:g}",
             f"amplifier_gain = {dac.amplifier_gain:g}",
             f"dac_full_scale = {dac.dac_full_scale:g}", ""]
    vs = ", ".join(f"{float(v):.1f}" for v in volts)
    for i, m in enumerate(bank.maps):
        f = np.maximum.accumulate(np.maximum(np.asarray(lifts[:, i], dtype=float), 0.0))
        lines += [f"[[module]]               # module {i + 1}", 'kind = "table"',
                  f"volts = [{vs}]",
                  "forces = [" + ", ".join(f"{x:.6e}" for x in f) + "]",
                  f"v_max = {float(m.v_max):.1f}", ""]
    return "\n".join(lines)
