"""Per-module force-to-voltage maps f2v_i and their inverses (Supplement, eq. S12-S14).

A map is monotone increasing on [0, f_max]: f2v(f) gives the voltage amplitude (V, at the
actuator, i.e. after the high-voltage amplifier) that produces the mean lift f (N); its inverse
force(V) is the lift produced by an amplitude V. Voltages above V_max are clamped (electrical
breakdown limit, or where extra voltage yields no extra lift).

Two kinds, chosen per module in configs/actuators.toml:
- "quadratic": f = gain (V - v0)^2 for v0 <= V <= v_max, 0 below v0 (DEA lift grows roughly
  with the square of the flapping amplitude, which grows with voltage above a threshold);
- "table": a monotone calibration table (V_k, f_k), piecewise-linear between points, capped
  at the first point beyond which force stops increasing.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from protocol import CONFIG_DIR, ConfigError, Section, load_toml

DEFAULT_ACTUATORS_TOML = CONFIG_DIR / "actuators.toml"


@dataclass(frozen=True)
class ForceVoltageMap:
    """One module's calibration. Units: V and N.

    kind: "quadratic" or "table". For quadratic, v0 (V), gain (N/V^2), v_max (V).
    For table, volts and forces (same length, volts strictly increasing, forces non-decreasing).
    """

    kind: str = "quadratic"
    v0: float = 500.0
    gain: float = 2.3e-9
    v_max: float = 1900.0
    volts: tuple[float, ...] = ()
    forces: tuple[float, ...] = ()
    _vt: np.ndarray = field(init=False, repr=False, compare=False)
    _ft: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.kind == "table":
            vt = np.asarray(self.volts, dtype=float)
            ft = np.asarray(self.forces, dtype=float)
            if vt.ndim != 1 or vt.size < 2 or vt.size != ft.size:
                raise ConfigError("table f2v needs >= 2 (volts, forces) pairs of equal length")
            if np.any(np.diff(vt) <= 0):
                raise ConfigError(f"table f2v volts must increase strictly, got {self.volts}")
            if np.any(np.diff(ft) < 0) or ft[0] < 0:
                raise ConfigError(f"table f2v forces must be >= 0 and non-decreasing, got "
                                  f"{self.forces}")
            # cap where the force stops increasing (derivative vanishes), or at v_max when
            # that comes first; a cap between two points gets its interpolated point
            inc = np.nonzero(np.diff(ft) > 0)[0]
            last = int(inc[-1]) + 1 if inc.size else 0
            cap = min(float(self.v_max), float(vt[last]))
            keep = vt <= cap
            f_cap = float(np.interp(cap, vt, ft))
            vt, ft = vt[keep], ft[keep]
            if vt.size and vt[-1] < cap:
                vt, ft = np.append(vt, cap), np.append(ft, f_cap)
            if vt.size < 2 or ft[-1] <= 0.0:
                raise ConfigError(f"table f2v produces no lift below v_max={self.v_max} V "
                                  f"(volts {self.volts}, forces {self.forces})")
            object.__setattr__(self, "v_max", cap)
            object.__setattr__(self, "_vt", vt)
            object.__setattr__(self, "_ft", ft)
        elif self.kind == "quadratic":
            if not (self.gain > 0 and 0 <= self.v0 < self.v_max):
                raise ConfigError(f"quadratic f2v needs gain > 0 and 0 <= v0 < v_max, got "
                                  f"gain={self.gain}, v0={self.v0}, v_max={self.v_max}")
            object.__setattr__(self, "_vt", np.empty(0))
            object.__setattr__(self, "_ft", np.empty(0))
        else:
            raise ConfigError(f"f2v kind must be 'quadratic' or 'table', got {self.kind!r}")

    @property
    def table(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """(volts V, forces N) of a table map after capping at v_max (empty for quadratic)."""
        return tuple(self._vt.tolist()), tuple(self._ft.tolist())

    @property
    def f_max(self) -> float:
        """Largest lift (N), produced at v_max."""
        return float(self.force(np.array(self.v_max)))

    def force(self, volts: np.ndarray) -> np.ndarray:
        """f2v^-1: lift (N) produced by amplitude volts (V); clamps to [0, v_max]."""
        v = np.clip(np.asarray(volts, dtype=float), 0.0, self.v_max)
        if self.kind == "quadratic":
            s = np.maximum(v - self.v0, 0.0)
            return self.gain * s * s
        return np.interp(v, self._vt, self._ft, left=0.0)

    def voltage(self, force: np.ndarray) -> np.ndarray:
        """f2v: amplitude (V) for lift force (N); 0 V for f <= 0, v_max for f >= f_max."""
        f = np.asarray(force, dtype=float)
        if self.kind == "quadratic":
            v = self.v0 + np.sqrt(np.maximum(f, 0.0) / self.gain)
            return np.where(f <= 0.0, 0.0, np.minimum(v, self.v_max))
        ft, vt = self._ft, self._vt
        fc = np.clip(f, 0.0, ft[-1])
        # segment j: the last table point with ft[j] <= f, so a flat run maps to its highest
        # voltage and a force just above it continues on the next, increasing segment
        j = np.clip(np.searchsorted(ft, fc, side="right") - 1, 0, ft.size - 2)
        df = ft[j + 1] - ft[j]
        frac = np.where(df > 0.0, (fc - ft[j]) / np.where(df > 0.0, df, 1.0), 0.0)
        v = vt[j] + frac * (vt[j + 1] - vt[j])
        return np.where(f <= 0.0, 0.0, v)

    def scaled(self, factor: float) -> ForceVoltageMap:
        """A map whose lift is `factor` times this one's at every voltage (mapping error)."""
        if factor <= 0:
            raise ConfigError(f"mapping scale must be > 0, got {factor}")
        if self.kind == "quadratic":
            return ForceVoltageMap("quadratic", self.v0, self.gain * factor, self.v_max)
        return ForceVoltageMap("table", volts=self.volts,
                               forces=tuple(f * factor for f in self.forces), v_max=self.v_max)


@dataclass(frozen=True)
class ActuatorBank:
    """The four modules' maps, vectorized: voltages (..., 4) <-> forces (..., 4)."""

    maps: tuple[ForceVoltageMap, ForceVoltageMap, ForceVoltageMap, ForceVoltageMap]

    @property
    def v_max(self) -> np.ndarray:
        return np.array([m.v_max for m in self.maps])

    @property
    def f_max(self) -> np.ndarray:
        return np.array([m.f_max for m in self.maps])

    def voltages(self, forces: np.ndarray) -> np.ndarray:
        f = np.asarray(forces, dtype=float)
        return np.stack([m.voltage(f[..., i]) for i, m in enumerate(self.maps)], axis=-1)

    def forces(self, volts: np.ndarray) -> np.ndarray:
        v = np.asarray(volts, dtype=float)
        return np.stack([m.force(v[..., i]) for i, m in enumerate(self.maps)], axis=-1)

    def scaled(self, factors: tuple[float, ...] | np.ndarray) -> ActuatorBank:
        fs = [float(x) for x in factors]
        if len(fs) != 4:
            raise ConfigError(f"mapping error needs 4 factors, got {len(fs)}")
        return ActuatorBank(tuple(m.scaled(s) for m, s in zip(self.maps, fs, strict=True)))  # type: ignore[arg-type]


@dataclass(frozen=True)
class DacParams:
    """Drive signal: V(t) = V_amp / sqrt(2) * sqrt(sin(2 pi f t) + 1).

    flap_frequency: Hz. amplifier_gain: actuator V per DAC V (0-10 V -> 0-2000 V).
    """

    flap_frequency: float = 330.0
    amplifier_gain: float = 200.0
    dac_full_scale: float = 10.0

    @property
    def period(self) -> float:
        return 1.0 / self.flap_frequency

    @property
    def v_limit(self) -> float:
        """Largest amplitude the DAC + amplifier can produce (V at the actuator)."""
        return self.amplifier_gain * self.dac_full_scale


def drive_waveform(v_amp: np.ndarray, t: np.ndarray, f: float) -> np.ndarray:
    """Instantaneous drive voltage (V) for amplitude v_amp at time t (s) since cycle phase 0."""
    return np.asarray(v_amp) / np.sqrt(2.0) * np.sqrt(np.sin(2.0 * np.pi * f * np.asarray(t)) + 1.0)


def _map_from_table(sec: Section) -> ForceVoltageMap:
    kind = sec.str("kind", choices=("quadratic", "table"))
    if kind == "quadratic":
        sec.unknown_keys(["kind", "v0", "gain", "v_max"])
        return ForceVoltageMap("quadratic", v0=sec.float("v0", lo=0.0),
                               gain=sec.float("gain", lo=0.0, lo_open=True),
                               v_max=sec.float("v_max", lo=0.0, lo_open=True))
    sec.unknown_keys(["kind", "volts", "forces", "v_max"])
    volts = sec.floats("volts", lo=0.0)
    forces = sec.floats("forces", lo=0.0)
    if len(volts) != len(forces) or len(volts) < 2:
        raise ConfigError(f"{sec.where}: volts and forces need the same length >= 2 "
                          f"({len(volts)} vs {len(forces)})")
    return ForceVoltageMap("table", volts=volts, forces=forces,
                           v_max=sec.float("v_max", max(volts), lo=0.0, lo_open=True))


def load_actuators(path: str | Path = DEFAULT_ACTUATORS_TOML) -> tuple[ActuatorBank, DacParams]:
    """Load the four module maps and the DAC parameters from configs/actuators.toml."""
    data = load_toml(path)
    root = Section(data, str(path))
    mods = data.get("module")
    if not isinstance(mods, list) or len(mods) != 4:
        raise ConfigError(f"{path}: expected exactly four [[module]] tables, got "
                          f"{0 if not isinstance(mods, list) else len(mods)}")
    maps = []
    for i, m in enumerate(mods):
        try:
            maps.append(_map_from_table(Section(m, f"{path}:module[{i}]")))
        except ConfigError as exc:
            raise ConfigError(f"{path}:module[{i}]: {exc}") from exc
    dac = root.sub("dac")
    dac.unknown_keys(["flap_frequency", "amplifier_gain", "dac_full_scale"])
    dp = DacParams(
        flap_frequency=dac.float("flap_frequency", lo=1.0, hi=2000.0),
        amplifier_gain=dac.float("amplifier_gain", lo=0.0, lo_open=True),
        dac_full_scale=dac.float("dac_full_scale", lo=0.0, lo_open=True),
    )
    bank = ActuatorBank((maps[0], maps[1], maps[2], maps[3]))
    over = [i for i, m in enumerate(maps) if m.v_max > dp.v_limit]
    if over:
        raise ConfigError(f"{path}: module(s) {over} have v_max above the amplifier limit "
                          f"{dp.v_limit} V")
    return bank, dp
