"""Loopback integration: the emulator as a separate process on 127.0.0.1."""

from __future__ import annotations

import json
import select
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hil import free_udp_ports as _free_udp_ports
from plant_emulator import read_truth
from protocol import (
    FLAG_ENABLE,
    REPO,
    DacCommand,
    decode_dac_sync,
    decode_vicon,
    encode_dac_command,
)


@pytest.mark.integration
@pytest.mark.timeout(60)
def test_emulator_process_streams_and_watchdog_zeroes(tmp_path: Path) -> None:
    p_mocap, p_cmd, p_sync, p_ctl = _free_udp_ports(4)
    cfg = tmp_path / "emulator.toml"
    cfg.write_text(
        f'[paths]\nrobot = "{REPO}/configs/robot.toml"\n'
        f'actuators = "{REPO}/configs/actuators.toml"\n'
        f'scenarios = "{REPO}/configs/scenarios"\n'
        f'[network]\nmocap = "127.0.0.1:{p_mocap}"\ndac_command = "127.0.0.1:{p_cmd}"\n'
        f'dac_sync = "127.0.0.1:{p_sync}"\ncontrol = "127.0.0.1:{p_ctl}"\n'
        "[emulator]\nseed = 7\n")
    mocap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    mocap.bind(("127.0.0.1", p_mocap))
    mocap.setblocking(False)
    sync = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sync.bind(("127.0.0.1", p_sync))
    sync.setblocking(False)
    cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    summary, truth = tmp_path / "summary.json", tmp_path / "truth.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-m", "plant_emulator.cli", "--config", str(cfg), "--scenario",
         "nominal", "--summary", str(summary), "--truth", str(truth), "--duration", "30"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    frames: list[tuple[float, int]] = []
    syncs: list[tuple[float, object]] = []
    amps = (1100.0, 1100.0, 1100.0, 1100.0)  # ~0.4 m g: drives the modules, stays on the floor
    try:
        t_first = None
        deadline = time.monotonic() + 20.0
        seq = 0
        phase_end = None
        while time.monotonic() < deadline:
            ready, _, _ = select.select([sync, mocap], [], [], 0.01)
            now = time.monotonic()
            latest = None
            while sync in ready:
                try:
                    s = decode_dac_sync(sync.recv(256))
                except BlockingIOError:
                    break
                syncs.append((now, s))
                latest = s
            while mocap in ready:
                try:
                    pkt = decode_vicon(mocap.recv(2048))
                except BlockingIOError:
                    break
                frames.append((now, pkt.frame))
            if latest is not None and t_first is None:
                t_first = now
                phase_end = t_first + 1.5
            if latest is not None and phase_end is not None and now < phase_end:
                seq += 1  # command phase: the cycle after next, for each newest sync
                cmd.sendto(encode_dac_command(DacCommand(seq, latest.cycle + 2, amps,
                                                         FLAG_ENABLE)), ("127.0.0.1", p_cmd))
            if phase_end is not None and now > phase_end + 1.0:
                break
        assert t_first is not None, "no DAC sync received from the emulator"
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=15)
        for s_ in (mocap, sync, cmd):
            s_.close()
    assert proc.returncode == 0
    # rates over the received windows (after the first sync)
    assert t_first is not None and phase_end is not None
    span = syncs[-1][0] - syncs[0][0]
    cycles = np.array([s.cycle for _, s in syncs])  # type: ignore[attr-defined]
    assert (cycles[-1] - cycles[0]) / span == pytest.approx(330.0, rel=0.05)
    assert len(np.unique(cycles)) / (cycles[-1] - cycles[0] + 1) > 0.9
    f_times = np.array([t for t, _ in frames])
    f_num = np.array([f for _, f in frames])
    assert (f_num.max() - f_num.min()) / (f_times.max() - f_times.min()) == \
        pytest.approx(400.0, rel=0.05)
    assert len(np.unique(f_num)) / (f_num.max() - f_num.min() + 1) > 0.9
    during = [s for t, s in syncs if t < phase_end]
    after = [s for t, s in syncs if t > phase_end + 0.5]
    n_before = during[-1].watchdog  # type: ignore[attr-defined]
    assert during[-1].applied > 300  # type: ignore[attr-defined]
    assert after and after[-1].watchdog == n_before + 1  # type: ignore[attr-defined]
    rep = json.loads(summary.read_text())
    trip = rep["watchdog"]["events"][-1]  # the trip after the commands stopped
    assert rep["watchdog"]["trips"] == n_before + 1 and trip["recovered_at"] is None
    assert rep["packets"]["sent"] > 0 and rep["dac"]["applied"] > 300
    assert rep["crash"] is None and 0.9 < rep["real_time_factor"] < 1.1
    log = read_truth(truth)
    t = log["t"]
    driven = (t > trip["t"] - 0.5) & (t < trip["t"])
    zeroed = t > trip["t"] + 0.1 + 0.01  # ramp over, one cycle later
    assert np.allclose(log["amplitudes"][driven], 1100.0)
    assert zeroed.sum() > 100 and np.all(log["amplitudes"][zeroed] == 0.0)
    assert np.all(log["forces"][zeroed] < 1e-6)  # the lift follows (filter + delay)
    assert "watchdog_trip" in set(log["event_kind"].tolist())
