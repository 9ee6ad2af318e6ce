"""The config files of one HIL run: a copy of configs/emulator.toml on free loopback ports.

The copy names every [paths] entry absolutely (it lives in the run folder, not in configs/),
sends the flight log into the run folder, and, when a feedback rate or a policy is chosen,
points [paths].controller / [paths].policies at run-local copies (the flight server reads
its feedback rate from configs/controller.toml [feedback].rate_hz and its policies from a
folder, one NAME.npz per trajectory).
"""

from __future__ import annotations

import dataclasses
import math
import random
import socket
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from protocol import REPO, load_policy, save_policy

BASE_CONFIG = REPO / "configs" / "emulator.toml"
POLICY_DIR = REPO / "policies"
SHIPPED_HIDDEN = 128
"""Hidden size of the shipped policies/NAME.npz (--hidden N selects policies/NAME_hN.npz)."""

NETWORK_KEYS = ("mocap", "dac_command", "dac_sync", "control")


# --------------------------------------------------------------------------- TOML writer


def _toml_key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() else _toml_value(k)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"TOML has no {v!r} in this writer")
        return repr(v)
    if isinstance(v, str):
        esc = v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n")
        return f'"{esc}"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def dumps_toml(doc: dict[str, Any], header: str = "") -> str:
    """A TOML document from nested dicts of scalars and lists (the shapes configs/ uses)."""
    lines = [f"# {ln}" if ln else "#" for ln in header.splitlines()]

    def table(d: dict[str, Any], name: str) -> None:
        scalars = [(k, v) for k, v in d.items() if not isinstance(v, dict)]
        subs = [(k, v) for k, v in d.items() if isinstance(v, dict)]
        if name and (scalars or not subs):
            lines.append("")
            lines.append(f"[{name}]")
        for k, v in scalars:
            lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
        for k, v in subs:
            table(v, f"{name}.{_toml_key(k)}" if name else _toml_key(k))

    table(doc, "")
    return "\n".join(lines).lstrip("\n") + "\n"


# --------------------------------------------------------------------------- ports, policy


EPHEMERAL_RANGE_FILE = Path("/proc/sys/net/ipv4/ip_local_port_range")


def _ephemeral_range() -> tuple[int, int]:
    """The kernel's range for sockets bound to port 0 (Linux default when unreadable)."""
    try:
        lo, hi = (int(v) for v in EPHEMERAL_RANGE_FILE.read_text().split())
    except (OSError, ValueError):
        return 32768, 60999
    return lo, hi


def _free(host: str, port: int) -> bool:
    """Whether both a UDP and a TCP socket can bind (host, port) now."""
    for kind in (socket.SOCK_DGRAM, socket.SOCK_STREAM):
        s = socket.socket(socket.AF_INET, kind)
        try:
            s.bind((host, port))
        except OSError:
            return False
        finally:
            s.close()
    return True


def free_udp_ports(n: int, host: str = "127.0.0.1") -> list[int]:
    """n distinct loopback ports that were free a moment ago (UDP and TCP), drawn outside
    the kernel's ephemeral range. A port from that range can be handed to any socket bound
    to port 0 between this call and the server's bind (the emulator's senders start first),
    and the server then fails with "Address already in use"; outside it only an explicit
    bind can take it. Falls back to ports bound to 0 when no such port is found."""
    lo, hi = _ephemeral_range()
    pool = range(10000, lo) if lo - 10000 >= 1000 else range(hi + 1, 65536)
    rng = random.SystemRandom()
    out: list[int] = []
    for _ in range(50 * n):
        if len(out) == n or len(pool) < n:
            break
        port = rng.choice(pool)
        if port not in out and _free(host, port):
            out.append(port)
    if len(out) == n:
        return out
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind((host, 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def policy_path(trajectory: str, hidden: int | None, policy: Path | None = None,
                policy_dir: Path = POLICY_DIR) -> Path:
    """The policy artifact to fly: --policy PATH, else policies/NAME_hN.npz for --hidden N
    (policies/NAME.npz when N is the shipped size or not given)."""
    if policy is not None:
        return Path(policy)
    if hidden is None or hidden == SHIPPED_HIDDEN:
        cand = policy_dir / f"{trajectory}.npz"
        if hidden is None or cand.exists():
            return cand
    return policy_dir / f"{trajectory}_h{hidden}.npz"


def stage_policy(src: Path, trajectory: str, dest_dir: Path) -> Path:
    """Copy a policy into dest_dir/NAME.npz under the trajectory's name (the server keys
    policies by their artifact name). Raises FileNotFoundError / protocol DecodeError."""
    if not src.exists():
        raise FileNotFoundError(f"no policy artifact {src} (train it with `rtmpc train`)")
    art = load_policy(src)
    if art.name != trajectory:
        art = dataclasses.replace(art, name=trajectory)
    dest_dir.mkdir(parents=True, exist_ok=True)
    out = dest_dir / f"{trajectory}.npz"
    save_policy(out, art)
    return out


# --------------------------------------------------------------------------- run config


@dataclass(frozen=True)
class RunFiles:
    """Paths of one flight's files inside its run folder."""

    dir: Path
    config: Path
    flight_log: Path
    truth: Path
    summary: Path
    server_out: Path
    emulator_out: Path

    @classmethod
    def in_dir(cls, d: Path) -> RunFiles:
        return cls(d, d / "config.toml", d / "flight.mcap", d / "truth.mcap",
                   d / "emulator.json", d / "server.log", d / "emulator.log")


def write_run_config(run_dir: Path, *, base: Path = BASE_CONFIG, rate_hz: int | None = None,
                     policy: Path | None = None, trajectory: str | None = None,
                     ports: list[int] | None = None, seed: int | None = None,
                     rt_priority: int = 0, server_cpus: list[int] | None = None,
                     controller: dict[str, dict[str, Any]] | None = None,
                     core: dict[str, Any] | None = None,
                     actuators: Path | None = None) -> RunFiles:
    """Write run_dir/config.toml (and controller.toml / policies/ when needed).

    rate_hz: feedback rate written into a copy of the controller config. controller: more
    keys for that copy, by section (e.g. {"geometric": {"bandwidth_scale": 0.6}}). policy: artifact
    staged as run_dir/policies/TRAJECTORY.npz (the only policy the server then loads).
    ports: four loopback ports for mocap, dac_command, dac_sync, control (default: free).
    rt_priority: SCHED_FIFO priority of the server's tick thread (0: the config's).
    server_cpus: CPU affinity of the server (None: the config's).
    core: keys set in the config's [core] (e.g. {"predict_ahead_ms": 11.0}).
    actuators: the server's actuator calibration ([paths] actuators; None: the config's),
    e.g. one `hil balance` measured.
    """
    run_dir = run_dir.resolve()
    run_dir.mkdir(parents=True, exist_ok=True)
    files = RunFiles.in_dir(run_dir)
    base = base.resolve()
    with base.open("rb") as fh:
        doc = tomllib.load(fh)
    paths = dict(doc.get("paths", {}))
    for k, v in paths.items():
        p = Path(v)
        paths[k] = str(p if p.is_absolute() else (base.parent / p).resolve())
    if actuators is not None:
        if not Path(actuators).is_file():
            raise FileNotFoundError(f"actuator calibration {actuators} not found")
        # the emulator keeps building its robot from the configured calibration
        paths.setdefault("plant_actuators", paths.get(
            "actuators", str((base.parent / "actuators.toml").resolve())))
        paths["actuators"] = str(Path(actuators).resolve())
    over = {sec: dict(keys) for sec, keys in (controller or {}).items()}
    if rate_hz is not None:
        over.setdefault("feedback", {})["rate_hz"] = int(rate_hz)
    if over:
        ctrl_src = Path(paths.get("controller", str(base.parent / "controller.toml")))
        with ctrl_src.open("rb") as fh:
            ctrl = tomllib.load(fh)
        for sec, keys in over.items():
            ctrl.setdefault(sec, {}).update(keys)
        what = ", ".join(f"[{sec}].{k} = {v}" for sec, keys in over.items()
                         for k, v in keys.items())
        ctrl_out = run_dir / "controller.toml"
        ctrl_out.write_text(dumps_toml(ctrl, f"copy of {ctrl_src} with {what}"))
        paths["controller"] = str(ctrl_out)
    if policy is not None:
        if trajectory is None:
            raise ValueError("a policy needs the trajectory it flies")
        stage_policy(policy, trajectory, run_dir / "policies")
        paths["policies"] = str(run_dir / "policies")
    doc["paths"] = paths
    ctl = dict(doc.get("control", {}))
    if "secret_file" in ctl and not Path(ctl["secret_file"]).is_absolute():
        ctl["secret_file"] = str((base.parent / ctl["secret_file"]).resolve())
    doc["control"] = ctl
    ports = ports if ports is not None else free_udp_ports(len(NETWORK_KEYS))
    net = dict(doc.get("network", {}))
    for key, port in zip(NETWORK_KEYS, ports, strict=True):
        net[key] = f"127.0.0.1:{port}"
    doc["network"] = net
    core_sec = dict(doc.get("core", {}))
    core_sec.update(core or {})
    # the run's config lives elsewhere: keep paths absolute
    if core_sec.get("c_policy") and not Path(core_sec["c_policy"]).is_absolute():
        core_sec["c_policy"] = str((base.parent / core_sec["c_policy"]).resolve())
    if core_sec:
        doc["core"] = core_sec
    srv = dict(doc.get("server", {}))
    srv["log_dir"] = str(run_dir)
    if rt_priority > 0:
        srv["sched_fifo_priority"] = int(rt_priority)
    if server_cpus is not None:
        srv["cpus"] = [int(c) for c in server_cpus]
    doc["server"] = srv
    if seed is not None:
        doc.setdefault("emulator", {})["seed"] = int(seed)
    doc.setdefault("telemetry", {})["enabled"] = False
    files.config.write_text(dumps_toml(doc, f"HIL run config, generated from {base}"))
    return files
