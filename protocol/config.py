"""Typed TOML configuration: loading and validation helpers shared by every package.

Every error names the file, the dotted key and the bad value.
"""

from __future__ import annotations

import builtins
import math
import os
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
"""The checkout the packages run from: configs/, references/ and policies/ lie in it."""
CONFIG_DIR = REPO / "configs"
"""The shipped configuration files (robot, actuators, estimator, scenarios, trajectories)."""


class ConfigError(ValueError):
    """A configuration file or value is missing, malformed or out of range."""


def load_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file; raise ConfigError naming the file on any failure."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError as exc:
        raise ConfigError(f"{p}: file not found") from exc
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read: {exc}") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{p}: not UTF-8 text: {exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from exc


class Section:
    """A view on one TOML table that reads typed, range-checked values.

    `where` is the dotted prefix used in error messages, e.g. ``robot.toml:robot``.
    """

    def __init__(self, table: Mapping[str, Any], where: str) -> None:
        if not isinstance(table, Mapping):
            raise ConfigError(f"{where}: expected a table, got {table!r}")
        self.table = table
        self.where = where

    def has(self, key: str) -> bool:
        return key in self.table

    def sub(self, key: str, default_empty: bool = False) -> Section:
        if key not in self.table:
            if default_empty:
                return Section({}, f"{self.where}.{key}")
            raise ConfigError(f"{self.where}.{key}: missing table")
        return Section(self.table[key], f"{self.where}.{key}")

    def _raw(self, key: str, default: Any) -> Any:
        if key in self.table:
            return self.table[key]
        if default is _REQUIRED:
            raise ConfigError(f"{self.where}.{key}: missing key")
        return default

    def float(
        self,
        key: str,
        default: Any = None,
        *,
        lo: float | None = None,
        hi: float | None = None,
        lo_open: bool = False,
    ) -> float:
        value = self._raw(key, _REQUIRED if default is None else default)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{self.where}.{key}: expected a number, got {value!r}")
        x = _as_float(value)
        if not math.isfinite(x):
            raise ConfigError(f"{self.where}.{key}: must be finite, got {value!r}")
        if lo is not None and (x < lo or (lo_open and x == lo)):
            op = ">" if lo_open else ">="
            raise ConfigError(f"{self.where}.{key}: must be {op} {lo}, got {value!r}")
        if hi is not None and x > hi:
            raise ConfigError(f"{self.where}.{key}: must be <= {hi}, got {value!r}")
        return x

    def int(self, key: str, default: Any = None, *, lo: int | None = None,
            hi: int | None = None) -> int:
        value = self._raw(key, _REQUIRED if default is None else default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{self.where}.{key}: expected an integer, got {value!r}")
        if lo is not None and value < lo:
            raise ConfigError(f"{self.where}.{key}: must be >= {lo}, got {value!r}")
        if hi is not None and value > hi:
            raise ConfigError(f"{self.where}.{key}: must be <= {hi}, got {value!r}")
        return int(value)

    def bool(self, key: str, default: Any = None) -> bool:
        value = self._raw(key, _REQUIRED if default is None else default)
        if not isinstance(value, bool):
            raise ConfigError(f"{self.where}.{key}: expected true or false, got {value!r}")
        return value

    def str(self, key: str, default: Any = None, *, choices: Sequence[str] | None = None) -> str:
        value = self._raw(key, _REQUIRED if default is None else default)
        if not isinstance(value, str):
            raise ConfigError(f"{self.where}.{key}: expected a string, got {value!r}")
        if choices is not None and value not in choices:
            raise ConfigError(
                f"{self.where}.{key}: must be one of {', '.join(choices)}; got {value!r}"
            )
        return value

    def floats(self, key: builtins.str, n: builtins.int | None = None, default: Any = None, *,
               lo: builtins.float | None = None,
               hi: builtins.float | None = None) -> tuple[builtins.float, ...]:
        value = self._raw(key, _REQUIRED if default is None else default)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{self.where}.{key}: expected a list of numbers, got {value!r}")
        if n is not None and len(value) != n:
            raise ConfigError(
                f"{self.where}.{key}: expected {n} numbers, got {len(value)}: {value!r}"
            )
        out = []
        for i, v in enumerate(value):
            if (isinstance(v, bool) or not isinstance(v, int | float)
                    or not math.isfinite(_as_float(v))):
                raise ConfigError(f"{self.where}.{key}[{i}]: expected a finite number, got {v!r}")
            if lo is not None and v < lo:
                raise ConfigError(f"{self.where}.{key}[{i}]: must be >= {lo}, got {v!r}")
            if hi is not None and v > hi:
                raise ConfigError(f"{self.where}.{key}[{i}]: must be <= {hi}, got {v!r}")
            out.append(float(v))
        return tuple(out)

    def unknown_keys(self, allowed: Sequence[builtins.str]) -> None:
        """Refuse keys not in `allowed` (typos must not pass silently)."""
        extra = sorted(set(self.table) - set(allowed))
        if extra:
            raise ConfigError(
                f"{self.where}: unknown key(s) {', '.join(extra)}; allowed: {', '.join(allowed)}"
            )


def _as_float(v: int | float) -> float:
    """float(v); an integer too large for a double becomes inf (then refused as non-finite)."""
    try:
        return float(v)
    except OverflowError:
        return math.inf


class _Required:
    pass


_REQUIRED: Any = _Required()


MIN_SECRET = 16
"""Bytes a shared secret (the control port's, the DAC link's) needs at least."""


def load_secret(s: Section, base_dir: Path) -> bytes:
    """The shared secret of section `s` from exactly one of `secret` (inline), `secret_file`
    (relative to base_dir) or `secret_env` (an environment variable), MIN_SECRET bytes or
    more."""
    given = [k for k in ("secret", "secret_file", "secret_env") if s.has(k)]
    if len(given) != 1:
        raise ConfigError(f"{s.where}: set exactly one of secret, secret_file, secret_env "
                          f"(found {', '.join(given) or 'none'})")
    key = given[0]
    raw = s.table[key]
    if not isinstance(raw, str) or not raw:
        raise ConfigError(f"{s.where}.{key}: expected a non-empty string")
    if key == "secret":
        secret = raw.encode()
    elif key == "secret_file":
        p = Path(raw) if Path(raw).is_absolute() else base_dir / raw
        try:
            secret = p.read_bytes().strip()
        except OSError as exc:
            raise ConfigError(f"{s.where}.secret_file: cannot read {p}: "
                              f"{exc.strerror}") from exc
    else:
        env = os.environ.get(raw)
        if env is None:
            raise ConfigError(f"{s.where}.secret_env: environment variable {raw} is not set")
        secret = env.encode()
    if len(secret) < MIN_SECRET:
        raise ConfigError(f"{s.where}.{key}: secret too short ({len(secret)} bytes, "
                          f"need at least {MIN_SECRET})")
    return secret


def load_optional_secret(root: Section, name: str, base_dir: Path) -> bytes | None:
    """The secret of the optional section `name` of a config file (`load_secret`; it may
    hold only secret, secret_file or secret_env), None without the section (e.g.
    [dac_link]: a plain DAC link)."""
    if not root.has(name):
        return None
    s = root.sub(name)
    s.unknown_keys(["secret", "secret_file", "secret_env"])
    return load_secret(s, base_dir)
