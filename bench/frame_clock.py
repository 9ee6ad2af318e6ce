"""Benchmark (not a test): what a 20 ms mocap delay spike costs, with and without the
server's frame clock (`[mocap] frame_clock`).

    .venv/bin/python bench/frame_clock.py [--repeats 3] [--json]

As tests/system/test_faults_realtime.py: one flight server (SCHED_FIFO on CPU 1 where permitted)
and `plant-emulator` (nominal) on loopback; the saccade with the geometric controller, clean
and with the frames of 2.10-2.12 s after `fly` (the fastest part) held back 20 ms, each
`--repeats` times, alternating; then the same with the frame clock off (frames stamped on
arrival). Printed: median truth RMS position error (cm) per case, how many flights
succeeded, and the spike's cost (spiked - clean).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from control_flood import flight_figures  # noqa: E402
from session import Session  # noqa: E402

SPIKE = {"kind": "mocap_delay", "at": 2.1, "duration": 0.02, "delay": 0.02}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    ns = ap.parse_args()
    out: dict[str, dict[str, list[dict[str, Any]]]] = {}
    for clock in (True, False):
        label = "frame clock on" if clock else "frame clock off"
        runs: dict[str, list[dict[str, Any]]] = {"clean": [], "spike": []}
        with tempfile.TemporaryDirectory(prefix="frameclock-") as tmp:
            s = Session(Path(tmp), overrides={("server.phaselock", "lost_timeout_ms"): 200.0,
                                              ("mocap", "frame_clock"): clock})
            try:
                s.start_emulator("nominal")
                s.start_server()
                s.wait_ready(60.0)
                for i in range(ns.repeats):
                    for kind in ("clean", "spike"):
                        s.restart_emulator("nominal", max_log_s=45.0)

                        spike = kind == "spike"
                        r = flight_figures(s, s.fly("saccade", at_start=(
                            lambda t, s=s: s.emu({"inject": SPIKE})) if spike else None))
                        runs[kind].append(r)
                        print(f"{label} {i + 1}/{ns.repeats} {kind}: RMS {r['rms_cm']:.3f} cm, "
                              f"{r['final_mode']}", file=sys.stderr)
            finally:
                s.close()
        out[label] = runs
    if ns.json:
        print(json.dumps(out))
        return 0
    print(f"| saccade, geometric controller (median of {ns.repeats}) | clean RMS (cm) | "
          f"20 ms spike RMS (cm) | spike cost (cm) | succeeded (clean / spike) |")
    print("|---|---|---|---|---|")
    for label, runs in out.items():
        c = float(np.median([r["rms_cm"] for r in runs["clean"]]))
        sp = float(np.median([r["rms_cm"] for r in runs["spike"]]))
        ok = [sum(r["success"] for r in runs[k]) for k in ("clean", "spike")]
        print(f"| {label} | {c:.2f} | {sp:.2f} | {sp - c:+.2f} | {ok[0]} / {ok[1]} of "
              f"{ns.repeats} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
