"""Where the server's longest tick gaps come from: a hover with the kernel's accounting beside it.

    .venv/bin/python bench/tick_gaps.py [--seconds 25] [--load N] [--io] [--sched-fifo 20] [--top 8]

Flies the service test's hover (bench/hover_rig.py's `Rig`, SCHED_FIFO, the DAC-sync
timeout widened to 200 ms) with a `HostWitness` (bench/host_witness.py) sampling the server's
tick thread, and prints the `--top` longest gaps between consecutive ticks after start-up with
what the kernel says of them: run-queue wait (runnable, no CPU given) and the hypervisor's steal
on the CPU it ran on; the rest is the server's own (its code ran, or it blocked). `--load N`
runs N busy processes at normal priority beside it, `--io` one that writes and fsyncs 64 MB
after 64 MB to a temporary file (the shared machine a CI run may get).
Prints a table, and with `--json` one JSON object as the last line.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from host_witness import HostWitness
from hover_flight import fly_hover
from hover_rig import Rig
from procstat import machine_load

from protocol import read_flight_log

HOG = "while True: pass"
WRITER = """
import os, sys
buf = os.urandom(1 << 20)
while True:
    with open(sys.argv[1], "wb") as f:
        for _ in range(64):
            f.write(buf)
        f.flush()
        os.fsync(f.fileno())
"""


def fly(workdir: Path, seconds: float, sched_fifo: int, load: int,
        io: bool = False) -> dict[str, Any]:
    """Hover `seconds` with `load` busy processes (and a writer with `io`) beside it; the gaps
    and their attribution."""
    machine = machine_load()  # what else runs, before the busy processes start
    hogs = [subprocess.Popen([sys.executable, "-c", HOG]) for _ in range(load)]
    if io:
        hogs.append(subprocess.Popen([sys.executable, "-c", WRITER, str(workdir / "io.bin")]))
    rig = Rig(workdir, sched_fifo=sched_fifo,
              extra_config={("server.phaselock", "lost_timeout_ms"): "200.0"})
    try:
        rig.start()
        assert rig.server is not None
        witness = HostWitness(rig.server.pid, sched_fifo=sched_fifo).start()
        timeline = fly_hover(rig, seconds)
        witness.stop()
        codes = rig.stop()
    finally:
        rig.close()
        for h in hogs:
            h.kill()
            h.wait()
    log = read_flight_log(rig.log_path)
    t = log.ticks["t"]
    gaps = np.diff(t)
    after = np.flatnonzero(t[1:] > t[0] + 0.5)  # start-up's first calls aside
    rows: list[dict[str, Any]] = []
    for i in after[np.argsort(gaps[after])[::-1]]:
        e = witness.explained(t[i], t[i + 1])
        rows.append({"t": float(t[i] - t[0]), "gap_ms": 1e3 * float(gaps[i]),
                     "wait_ms": None if e is None else 1e3 * e.wait,
                     "steal_ms": None if e is None else 1e3 * e.steal,
                     "lapse_ms": None if e is None else 1e3 * e.lapse,
                     "unexplained_ms": None if e is None else 1e3 * e.unexplained})
    long_ = [r for r in rows if r["gap_ms"] >= 20.0]
    left = [float(r["unexplained_ms"]) for r in long_ if r["unexplained_ms"] is not None]
    return {"seconds": seconds, "load": load, "io": io, "sched_fifo": sched_fifo,
            "exit_codes": list(codes), "failure": timeline.failure, "ticks": int(t.size),
            "witness_samples": witness.samples, "witness_fifo": witness.fifo,
            "gaps_ge_20ms": len(long_),
            "unattributed_gaps": len(long_) - len(left),
            "max_unexplained_ms_of_those": max(left, default=None),
            "rows": rows, "machine": machine}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=25.0, help="hover duration (s)")
    ap.add_argument("--load", type=int, default=0, help="busy processes beside the flight")
    ap.add_argument("--io", action="store_true", help="a writer (fsync) beside the flight")
    ap.add_argument("--sched-fifo", type=int, default=20, metavar="PRIO")
    ap.add_argument("--top", type=int, default=8, help="gaps to print")
    ap.add_argument("--json", action="store_true", help="last line: one JSON object")
    ns = ap.parse_args(argv)
    if ns.seconds <= 0 or ns.load < 0 or ns.top < 1:
        ap.error("--seconds > 0, --load >= 0 and --top >= 1")
    with tempfile.TemporaryDirectory(prefix="tick-gaps-") as d:
        r = fly(Path(d), ns.seconds, ns.sched_fifo, ns.load, ns.io)

    def f(x: float | None, digits: int = 1) -> str:
        return "-" if x is None else f"{x:.{digits}f}"

    print(f"{ns.seconds:g} s hover, {ns.load} busy processes{' and a writer' if ns.io else ''} "
          f"beside it, SCHED_FIFO "
          f"{ns.sched_fifo}: {r['ticks']} ticks, {r['witness_samples']} witness samples, "
          f"exit codes {r['exit_codes']}" +
          (f"; the hover ended early: {r['failure']}" if r["failure"] else ""))
    print(f"witness SCHED_FIFO: {'granted' if r['witness_fifo'] else 'refused'}")
    print("| t (s) | gap (ms) | run-queue wait (ms) | steal (ms) | witness lapse (ms) "
          "| the server's own (ms) |")
    print("|---|---|---|---|---|---|")
    for row in r["rows"][:ns.top]:
        print(f"| {row['t']:.2f} | {row['gap_ms']:.2f} | {f(row['wait_ms'], 2)} | "
              f"{f(row['steal_ms'], 0)} | {f(row['lapse_ms'], 1)} "
              f"| {f(row['unexplained_ms'], 2)} |")
    print(f"gaps >= 20 ms: {r['gaps_ge_20ms']} ({r['unattributed_gaps']} without witness "
          f"samples around them); the most of one left to the server: "
          f"{f(r['max_unexplained_ms_of_those'])} ms")
    if ns.json:
        r["rows"] = r["rows"][:ns.top]
        print(json.dumps(r))
    return 0 if r["exit_codes"] == [0, 0] else 1


if __name__ == "__main__":
    sys.exit(main())
