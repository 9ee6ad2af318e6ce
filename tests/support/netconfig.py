"""A minimal flight-server config on free loopback ports, for tests of the service shell."""

from __future__ import annotations

from pathlib import Path

from hil import free_udp_ports


def write_service_config(path: Path, secret: str) -> tuple[int, int, int, int]:
    """Write a [network] / [server] / [control] config to `path`; returns the ports
    (mocap, dac_command, dac_sync, control)."""
    mocap, cmd, sync, ctl = free_udp_ports(4)
    path.write_text(
        "[network]\n"
        f'mocap = "127.0.0.1:{mocap}"\ndac_command = "127.0.0.1:{cmd}"\n'
        f'dac_sync = "127.0.0.1:{sync}"\ncontrol = "127.0.0.1:{ctl}"\n'
        f'[server]\nlog_dir = "logs"\n[control]\nsecret = "{secret}"\n')
    return mocap, cmd, sync, ctl
