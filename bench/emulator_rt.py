"""Benchmark of the plant emulator (not a test): real-time factor, substep rate, schedule
lateness and CPU use.

    .venv/bin/python bench/emulator_rt.py [--seconds 10] [--scenario nominal] [--json]

Part 1 runs the sans-I/O core flat out in lockstep (1 kHz advance, a DAC command per cycle):
substeps per CPU second and the achievable real-time factor. Part 2 starts `plant-emulator`
as a process on free loopback ports with a client that answers each DAC sync with a command
for the cycle after next, and reads its summary: real-time factor, CPU fraction of one core,
and send lateness (actual send time minus the scheduled deliver_at) p50 / p99 / p99.9.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from hil import free_udp_ports as _free_ports  # noqa: E402
from plant_emulator import (  # noqa: E402
    PlantCore,
    SyncDelivery,
    load_scenario,
)
from protocol import DacCommand, decode_dac_sync, encode_dac_command  # noqa: E402
from robot_model import (  # noqa: E402
    load_actuators,
    load_robot_params,
)

AMPS = (1100.0, 1100.0, 1100.0, 1100.0)  # drives the modules, robot stays on the floor


def bench_core(scenario: str, seconds: float) -> dict[str, float]:
    robot = load_robot_params()
    bank, dac = load_actuators()
    sc = load_scenario(scenario)
    x0 = np.zeros(13)
    x0[2], x0[6] = 0.5, 1.0  # airborne: the full integrator, no floor shortcut
    core = PlantCore(robot, bank, dac, sc, np.random.default_rng(0), x0=x0)
    seq = 0
    c0, w0 = time.process_time(), time.perf_counter()
    n = int(seconds * 1000)
    for i in range(1, n + 1):
        outs = core.advance(i * 1e-3)
        for o in outs:
            if isinstance(o, SyncDelivery):
                seq += 1
                k = decode_dac_sync(o.data).cycle + 2
                core.receive_command(encode_dac_command(DacCommand(seq, k, AMPS)), core.t)
        if core.crash is not None:  # keep the integrator busy: restart in the air
            core = PlantCore(robot, bank, dac, sc, np.random.default_rng(i), x0=x0, t0=core.t)
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    return {"core_sim_s": seconds, "core_cpu_s": cpu, "core_wall_s": wall,
            "core_rtf_max": seconds / cpu, "substep_hz": core.scenario.substep ** -1,
            "substeps_per_cpu_s": seconds / core.scenario.substep / cpu,
            "core_cpu_per_sim_s": cpu / seconds}


def bench_shell(scenario: str, seconds: float) -> dict[str, object]:
    p_mocap, p_cmd, p_sync, p_ctl = _free_ports(4)
    with tempfile.TemporaryDirectory() as tmp:
        cfg = Path(tmp) / "emulator.toml"
        base = (ROOT / "configs" / "emulator.toml").read_text()
        em = base[base.index("[emulator]"):]
        cfg.write_text(
            f'[paths]\nrobot = "{ROOT}/configs/robot.toml"\n'
            f'actuators = "{ROOT}/configs/actuators.toml"\n'
            f'scenarios = "{ROOT}/configs/scenarios"\n'
            f'[network]\nmocap = "127.0.0.1:{p_mocap}"\ndac_command = "127.0.0.1:{p_cmd}"\n'
            f'dac_sync = "127.0.0.1:{p_sync}"\ncontrol = "127.0.0.1:{p_ctl}"\n' + em)
        summary = Path(tmp) / "summary.json"
        sync = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sync.bind(("127.0.0.1", p_sync))
        sync.setblocking(False)
        mocap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        mocap.bind(("127.0.0.1", p_mocap))
        mocap.setblocking(False)
        cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        proc = subprocess.Popen(
            [sys.executable, "-m", "plant_emulator.cli", "--config", str(cfg), "--scenario",
             scenario, "--summary", str(summary), "--truth", str(Path(tmp) / "t.mcap"),
             "--duration", str(seconds)], cwd=ROOT, stderr=subprocess.DEVNULL)
        seq = 0
        while proc.poll() is None:
            select.select([sync, mocap], [], [], 0.05)
            latest = None
            while True:
                try:
                    latest = decode_dac_sync(sync.recv(256))
                except BlockingIOError:
                    break
            while True:
                try:
                    mocap.recv(2048)
                except BlockingIOError:
                    break
            if latest is not None:
                seq += 1
                cmd.sendto(encode_dac_command(DacCommand(seq, latest.cycle + 2, AMPS)),
                           ("127.0.0.1", p_cmd))
        rep = json.loads(summary.read_text())
    lat = rep["send_lateness_us"]
    return {"shell_seconds": rep["wall_time"], "real_time_factor": rep["real_time_factor"],
            "cpu_fraction": rep["cpu_fraction"], "busy_fraction": rep["busy_fraction"],
            "lateness_p50_us": lat["p50"], "lateness_p99_us": lat["p99"],
            "lateness_p999_us": lat["p999"], "lateness_max_us": lat["max"],
            "mocap_sent": rep["packets"]["sent"], "sync_sent": rep["packets"]["sync_sent"],
            "dac_applied": rep["dac"]["applied"], "dac_late": rep["dac"]["late"],
            "dac_missed": rep["dac"]["missed"], "watchdog_trips": rep["watchdog"]["trips"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--scenario", default="nominal")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args()
    out: dict[str, object] = {"scenario": args.scenario}
    out.update(bench_core(args.scenario, min(args.seconds, 5.0)))
    out.update(bench_shell(args.scenario, args.seconds))
    try:
        out["load_average_1min"] = os.getloadavg()[0]
    except OSError:
        pass
    if args.json:
        print(json.dumps(out))
        return
    for k, v in out.items():
        print(f"{k:>22}: {v:.4g}" if isinstance(v, float) else f"{k:>22}: {v}")


if __name__ == "__main__":
    main()
