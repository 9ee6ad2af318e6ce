"""The DAC's output stage and the high-voltage amplifiers, between the command and the module.

The amplitude a command asks for (V at the actuator) is a DAC voltage a / G_nom (G_nom the
nominal amplifier gain, DAC full scale FS); the DAC quantizes it to `dac_bits` over [0, FS]
(code = round(V_dac / FS (2^bits - 1))); each amplifier channel multiplies by
G_nom (1 + gain_error_i) and adds offset_i (V). dac_bits = 0 switches quantization off.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class AmplifierScenario:
    """dac_bits (0 = ideal), gain_error (4, fraction), offset (4, V at the actuator)."""

    dac_bits: int
    gain_error: tuple[float, float, float, float]
    offset: tuple[float, float, float, float]


class AmplifierChain:
    """amplitudes (V, requested at the actuator) -> voltages the modules really get (V)."""

    def __init__(self, sc: AmplifierScenario, gain: float, full_scale: float) -> None:
        self.gain = float(gain)
        self.fs = float(full_scale)
        self.levels = float(2 ** sc.dac_bits - 1) if sc.dac_bits > 0 else 0.0
        self.g = self.gain * (1.0 + np.asarray(sc.gain_error, dtype=float))
        self.off = np.asarray(sc.offset, dtype=float)
        self.ideal = (self.levels == 0.0 and not np.any(self.g != self.gain)
                      and not np.any(self.off))
        self._channels = list(zip(self.g.tolist(), self.off.tolist(), strict=True))

    def output(self, amplitudes: np.ndarray) -> np.ndarray:
        """Actuator voltages (V, >= 0) for requested amplitudes (4,) V."""
        return np.array(self.voltages(np.asarray(amplitudes, dtype=float).tolist()))

    def voltages(self, amplitudes: Sequence[float]) -> list[float]:
        """`output` in float arithmetic: 4 floats (V) in and out."""
        if self.ideal:
            return [float(a) for a in amplitudes]
        gain, fs, levels = self.gain, self.fs, self.levels
        out = []
        for a, (g, off) in zip(amplitudes, self._channels, strict=True):
            v_dac = min(max(0.0, a / gain), fs)
            if levels > 0.0:
                v_dac = round(v_dac * (levels / fs)) * (fs / levels)
            out.append(max(v_dac * g + (off if a > 0.0 else 0.0), 0.0))
        return out
