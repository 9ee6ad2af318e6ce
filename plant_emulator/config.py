"""Configuration of the real-time shell: [paths], [network] and [emulator] of the config file."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from protocol import ConfigError, Section, load_optional_secret, load_toml


def parse_endpoint(text: str, where: str) -> tuple[str, int]:
    """'HOST:PORT' -> (host, port); errors name the key."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(f"{where}: expected HOST:PORT, got {text!r}")
    return host, int(port)


@dataclass(frozen=True)
class ShellConfig:
    """[emulator]: seed; truth_rate_hz (Hz); truth_flush_interval (s); truth_chunk_bytes;
    timer_lead (s, timerfd fires this early, then spins); max_wake_interval (s); gc_freeze."""

    seed: int = 1
    truth_rate_hz: float = 1000.0
    truth_flush_interval: float = 1.0
    truth_chunk_bytes: int = 262144
    timer_lead: float = 0.0002
    max_wake_interval: float = 0.002
    gc_freeze: bool = True


@dataclass(frozen=True)
class EmulatorConfig:
    """Everything the shell reads from the config file (paths resolved against it).
    actuators: the calibration the plant's true maps are built from ([paths] plant_actuators,
    else [paths] actuators)."""

    robot: Path
    actuators: Path
    scenarios: Path
    mocap: tuple[str, int]
    dac_command: tuple[str, int]
    dac_sync: tuple[str, int]
    shell: ShellConfig
    dac_key: bytes | None = field(default=None, repr=False)
    """The DAC link's key ([dac_link]; protocol.dac_auth), None for a plain link."""


def load_emulator_config(path: str | Path) -> EmulatorConfig:
    path = Path(path)
    data = load_toml(path)
    root = Section(data, str(path))
    base = path.resolve().parent
    paths = root.sub("paths")
    net = root.sub("network")
    em = root.sub("emulator", default_empty=True)
    em.unknown_keys(["seed", "truth_rate_hz", "truth_flush_interval", "truth_chunk_bytes",
                     "timer_lead", "max_wake_interval", "gc_freeze"])
    d = ShellConfig()
    shell = ShellConfig(
        seed=em.int("seed", d.seed, lo=0),
        truth_rate_hz=em.float("truth_rate_hz", d.truth_rate_hz, lo=1.0, hi=10000.0),
        truth_flush_interval=em.float("truth_flush_interval", d.truth_flush_interval,
                                      lo=0.01, hi=60.0),
        truth_chunk_bytes=em.int("truth_chunk_bytes", d.truth_chunk_bytes, lo=1024),
        timer_lead=em.float("timer_lead", d.timer_lead, lo=0.0, hi=0.01),
        max_wake_interval=em.float("max_wake_interval", d.max_wake_interval, lo=1e-4, hi=0.1),
        gc_freeze=em.bool("gc_freeze", d.gc_freeze),
    )

    def rel(key: str) -> Path:
        p = Path(paths.str(key))
        return p if p.is_absolute() else base / p

    # the robot's own modules: [paths] plant_actuators where the server flies another
    # calibration of them (hil run --actuators), else the server's [paths] actuators
    plant_actuators = "plant_actuators" if paths.has("plant_actuators") else "actuators"
    return EmulatorConfig(
        robot=rel("robot"),
        actuators=rel(plant_actuators),
        scenarios=rel("scenarios"),
        mocap=parse_endpoint(net.str("mocap"), f"{path}:network.mocap"),
        dac_command=parse_endpoint(net.str("dac_command"), f"{path}:network.dac_command"),
        dac_sync=parse_endpoint(net.str("dac_sync"), f"{path}:network.dac_sync"),
        shell=shell,
        dac_key=load_optional_secret(root, "dac_link", base),
    )
