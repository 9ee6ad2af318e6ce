"""Rig families: the differences between real rigs, declared beside the rig they vary.

A scenario's `[rig]` table declares, per physical parameter of the emulator, how far another
hand-built robot or another lab's rig is from the scenario's own values. Each entry is an
inline table with a `why` (the reason a lab would see that spread) and one of three kinds:

    scale = s      value * (1 + U(-s, s)), each element of a vector drawn on its own
    add = a        value + U(-a, a), each element drawn on its own
    choice = [..]  one of the listed values, equally likely

`draw_rig(data, family, rig_seed)` returns the scenario table with one member of the family
drawn. The rig seed has its own random stream, apart from the emulator seed that drives the
disturbances and the sensor noise, so a flight is fixed by (scenario, rig seed, emulator seed).
A rig seed of None is the scenario as written: the nominal rig is one fixed member.
The drawn table is validated like any scenario, so a family that reaches outside a parameter's
physical range fails loudly at load time.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from protocol import ConfigError

RIG_STREAM = 0x5219
"""First word of the rig draws' seed sequence: default_rng([RIG_STREAM, rig_seed])."""

KINDS = ("scale", "add", "choice")


@dataclass(frozen=True)
class Variation:
    """How one parameter `section.key` varies over the family."""

    section: str
    key: str
    kind: str
    spread: float
    choices: tuple[float, ...]
    why: str

    @property
    def name(self) -> str:
        return f"{self.section}.{self.key}"


@dataclass(frozen=True)
class RigFamily:
    """The variations of a scenario's `[rig]` table, sorted by name (the draw order)."""

    variations: tuple[Variation, ...] = ()

    def names(self) -> tuple[str, ...]:
        return tuple(v.name for v in self.variations)


@dataclass(frozen=True)
class RigDraw:
    """One member of a family: its seed and every drawn value by `section.key`."""

    seed: int
    values: tuple[tuple[str, float | tuple[float, ...]], ...]

    def as_dict(self) -> dict[str, Any]:
        return {"rig_seed": self.seed,
                "values": {k: list(v) if isinstance(v, tuple) else v for k, v in self.values}}


def _variation(section: str, key: str, spec: Any, where: str) -> Variation:
    at = f"{where}.{section}.{key}"
    if not isinstance(spec, dict):
        raise ConfigError(f"{at}: expected an inline table like {{ scale = 0.1, why = \"...\" }}, "
                          f"got {spec!r}")
    unknown = sorted(set(spec) - {*KINDS, "why"})
    if unknown:
        raise ConfigError(f"{at}: unknown keys {unknown} (allowed: {', '.join(KINDS)}, why)")
    kinds = [k for k in KINDS if k in spec]
    if len(kinds) != 1:
        raise ConfigError(f"{at}: give exactly one of {', '.join(KINDS)}, got {kinds or 'none'}")
    why = spec.get("why")
    if not isinstance(why, str) or not why.strip():
        raise ConfigError(f"{at}.why: every variation states the reason a lab would see it")
    kind = kinds[0]
    if kind == "choice":
        raw = spec["choice"]
        if (not isinstance(raw, list) or not raw
                or not all(isinstance(c, int | float) and not isinstance(c, bool) for c in raw)):
            raise ConfigError(f"{at}.choice: expected a non-empty list of numbers, got {raw!r}")
        return Variation(section, key, kind, 0.0, tuple(float(c) for c in raw), why)
    s = spec[kind]
    if isinstance(s, bool) or not isinstance(s, int | float) or not math.isfinite(s) or s < 0:
        raise ConfigError(f"{at}.{kind}: expected a finite number >= 0, got {s!r}")
    if kind == "scale" and s >= 1.0:
        raise ConfigError(f"{at}.scale: must be below 1 (a scale of 1 + U(-s, s) stays "
                          f"positive), got {s}")
    return Variation(section, key, kind, float(s), (), why)


def family_from_dict(raw: Any, where: str) -> RigFamily:
    """Parse a `[rig]` table: `[rig.SECTION]` tables of `key = { kind = ..., why = ... }`."""
    if raw is None:
        return RigFamily()
    if not isinstance(raw, dict):
        raise ConfigError(f"{where}: expected tables [rig.SECTION], got {raw!r}")
    out: list[Variation] = []
    for section in sorted(raw):
        entries = raw[section]
        if not isinstance(entries, dict):
            raise ConfigError(f"{where}.{section}: expected a table of parameters, "
                              f"got {entries!r}")
        for key in sorted(entries):
            out.append(_variation(section, key, entries[key], where))
    return RigFamily(tuple(out))


def _drawn(v: Variation, value: Any, rng: np.random.Generator, at: str
           ) -> float | tuple[float, ...]:
    if v.kind == "choice":
        return v.choices[int(rng.integers(len(v.choices)))]
    vector = isinstance(value, list)
    base = np.asarray(value if vector else [value], dtype=float)
    if not np.all(np.isfinite(base)):
        raise ConfigError(f"{at}: the family varies a non-numeric value {value!r}")
    u = rng.uniform(-v.spread, v.spread, size=base.shape)
    new = base * (1.0 + u) if v.kind == "scale" else base + u
    return tuple(float(x) for x in new) if vector else float(new[0])


def draw_rig(data: dict[str, Any], family: RigFamily, rig_seed: int, where: str
             ) -> tuple[dict[str, Any], RigDraw]:
    """The scenario table `data` with one member of `family` drawn by `rig_seed` (>= 0)."""
    if isinstance(rig_seed, bool) or not isinstance(rig_seed, int) or rig_seed < 0:
        raise ConfigError(f"{where}: rig seed must be an integer >= 0, got {rig_seed!r}")
    if not family.variations:
        raise ConfigError(f"{where}: a rig seed was given but the scenario declares no [rig] "
                          "family to draw from")
    out = copy.deepcopy(data)
    rng = np.random.default_rng([RIG_STREAM, rig_seed])
    values: list[tuple[str, float | tuple[float, ...]]] = []
    for v in family.variations:
        at = f"{where}.rig.{v.name}"
        section = out.get(v.section)
        if not isinstance(section, dict) or v.key not in section:
            raise ConfigError(f"{at}: the scenario has no {v.name} to vary")
        new = _drawn(v, section[v.key], rng, at)
        section[v.key] = list(new) if isinstance(new, tuple) else new
        values.append((v.name, new))
    return out, RigDraw(rig_seed, tuple(values))
