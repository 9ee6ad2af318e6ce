"""Real-time hover benchmark (not a test): the real `flight-server` against `plant-emulator`.

    .venv/bin/python bench/realtime_hover.py [--seconds 60] [--sched-fifo PRIO] [--load N]
        [--scenario nominal] [--arm-early-us US] [--json] [--no-docs] [--keep DIR]

Both programs run as separate processes on free loopback ports with a temporary copy of
configs/emulator.toml. Through the control port: wait for a healthy estimate, arm, take
off, hover `--seconds`, land, disarm; SIGINT both. The figures come from the server's flight
log (every tick: lateness and compute time), its final status (mocap-to-DAC latency, DAC
counters), the emulator's truth log (position error against the hover point) and summary,
and psutil (CPU of each process during the hover). Tick figures are over the hover window.

`--sched-fifo PRIO` sets [server].sched_fifo_priority = PRIO and starts the emulator under
SCHED_FIFO PRIO - 1 (both fall back to the default policy where the OS refuses), the server
pinned to CPU 1 and the emulator to CPU 0: Linux throttles real-time tasks per CPU (a 50 ms
stall once they use 95 % of a second), and the two together need more than one CPU.
`--arm-early-us US` flies [server].timer_arm_early_us = US instead of the config's (the
timerfd fires that early, then the loop spins to the deadline).
`--load N` runs N busy processes (`while True: pass`, bench/tick_gaps.py's) beside the
flight, from before the start to the end.
The section "Real-time hover" of docs/benchmarks.md is replaced with the figures (one
sub-section per policy: default / SCHED_FIFO, and per --load), unless `--no-docs`.
With `--json` the last line of the output is one JSON object with the figures.

The rig is bench/hover_rig.py's `Rig` and the flight bench/hover_flight.py's `fly_hover`.
The figures come from bench/figures.py's `analyse`. The table and the docs section are
written by bench/reports.py.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # bench's modules, also with -m
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # the packages, uninstalled too

from figures import analyse
from hover_flight import fly_hover
from hover_rig import Rig
from procstat import machine_load
from reports import hover_table, update_hover_docs
from tick_gaps import HOG

from plant_emulator import read_truth
from protocol import read_flight_log


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="hover duration (s)")
    ap.add_argument("--sched-fifo", type=int, default=0, metavar="PRIO",
                    help="SCHED_FIFO priority for the server (emulator PRIO - 1); 0: off")
    ap.add_argument("--load", type=int, default=0, metavar="N",
                    help="busy processes beside the flight")
    ap.add_argument("--scenario", default="nominal")
    ap.add_argument("--arm-early-us", type=float, default=None, metavar="US",
                    help="[server].timer_arm_early_us for this flight (default: the config's)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", action="store_true", help="last line: one JSON object")
    ap.add_argument("--no-docs", action="store_true", help="do not update docs/benchmarks.md")
    ap.add_argument("--keep", type=Path, help="keep config, logs and outputs in this folder")
    ns = ap.parse_args(argv)
    if ns.load < 0:
        ap.error("--load must be >= 0")
    if ns.arm_early_us is not None and not 0.0 <= ns.arm_early_us < 1000.0:
        ap.error("--arm-early-us must be in [0, 1000) us (the tick period is 1000 us)")
    extra = ({} if ns.arm_early_us is None
             else {("server", "timer_arm_early_us"): repr(float(ns.arm_early_us))})
    workdir = ns.keep or Path(tempfile.mkdtemp(prefix="rt-hover-"))
    load = machine_load()  # what else runs, before the busy processes start
    hogs = [subprocess.Popen([sys.executable, "-c", HOG]) for _ in range(ns.load)]
    rig = Rig(workdir, scenario=ns.scenario, seed=ns.seed, sched_fifo=ns.sched_fifo,
              extra_config=extra)
    try:
        rig.start()
        tl = fly_hover(rig, ns.seconds)
        codes = rig.stop()
    finally:
        rig.close()
        for h in hogs:
            h.kill()
            h.wait()
    summary = json.loads(rig.summary_path.read_text())
    r = analyse(read_flight_log(rig.log_path), read_truth(rig.truth_path), summary, tl)
    r.update(sched_fifo=ns.sched_fifo, scenario=ns.scenario, exit_codes=list(codes),
             busy=ns.load, arm_early_us=ns.arm_early_us,
             date=_dt.datetime.now().strftime("%Y-%m-%d %H:%M"), load=load,
             host=f"{platform.node()} ({os.cpu_count()} CPUs)")
    print(hover_table(r))
    print(f"exit codes server/emulator: {codes}; crash: {r['crash']}; "
          f"load: {load}; files in {workdir}")
    if not ns.no_docs:
        cmd = "python bench/realtime_hover.py" + (f" --seconds {ns.seconds:g}"
                                                  if ns.seconds != 60.0 else "") + \
            (f" --sched-fifo {ns.sched_fifo}" if ns.sched_fifo else "") + \
            (f" --load {ns.load}" if ns.load else "") + \
            (f" --arm-early-us {ns.arm_early_us:g}" if ns.arm_early_us is not None else "")
        update_hover_docs(r, cmd)
    if ns.json:
        print(json.dumps(r))
    return 0 if codes == (0, 0) else 1


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["main"]
