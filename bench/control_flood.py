"""Benchmark (not a test): what a control-port flood costs the 1 kHz schedule.

    .venv/bin/python bench/control_flood.py [--pairs 3] [--rate 10000] [--sources 4] [--json]

One flight server (SCHED_FIFO on CPU 1 where permitted) and `plant-emulator` (nominal) on
loopback, as in tests/system/test_faults_realtime.py. Saccades with the geometric controller are
flown in pairs, clean then flooded (`--sources` processes sending signed `status` requests
at `--rate` datagrams/s in all for the whole flight), alternating so that both see the same
host. Per flight, from the flight log over the flight: tick lateness p50 / p99 / p99.9 (us),
skipped ticks (share of the grid), and the truth RMS position error (cm). Printed: the
medians over the pairs of each figure, clean and flooded, and their ratio.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from figures import tick_continuity  # noqa: E402
from flood import Flood  # noqa: E402
from session import Flight, Session  # noqa: E402

from hil import (  # noqa: E402
    flight_metrics,
    flight_record,
)
from plant_emulator import read_truth  # noqa: E402
from protocol import (  # noqa: E402
    load_reference,
    read_flight_log,
)

SACCADE = load_reference(ROOT / "references" / "saccade.npz")
FIGURES = ("late_p50_us", "late_p99_us", "late_p999_us", "skipped_share", "rms_cm")


def flight_figures(s: Session, fl: Flight) -> dict[str, Any]:
    """Tick lateness p50 / p99 / p99.9 (us) and skipped share over a flight, from the flight
    log, and its truth RMS position error (cm) and success (rtmpc.metrics)."""
    time.sleep(1.2)  # the truth log is flushed every second
    assert s.emulator is not None
    log = read_flight_log(s.flight_log)
    t = log.ticks["t"]
    w = (t >= fl.t_fly) & (t <= fl.t_end)
    late = log.ticks["tick_late_us"][w]
    cont = tick_continuity(t[w], late)
    ticks = {k: v[(t >= fl.t_fly - 0.3) & (t <= fl.t_end)] for k, v in log.ticks.items()}
    rec, _ = flight_record(ticks, log.status, read_truth(s.emulator.truth), None, SACCADE)
    m = flight_metrics(rec, SACCADE)
    p50, p99, p999 = np.nanpercentile(late, [50, 99, 99.9])
    return {"late_p50_us": float(p50), "late_p99_us": float(p99), "late_p999_us": float(p999),
            "skipped_share": cont["missing"] / max(cont["span"], 1),
            "rms_cm": float(m["rms_position_cm"]), "success": bool(m["success"]),
            "final_mode": fl.final_mode}


def one_flight(s: Session, flood: Flood | None) -> dict[str, Any]:
    s.restart_emulator("nominal", max_log_s=45.0)
    c0 = s.status()["server"]["control"]["received"]
    fl = s.fly("saccade", at_start=(lambda t: flood.start()) if flood else None)
    sent = flood.join()["sent"] if flood else 0
    received = s.status()["server"]["control"]["received"] - c0
    return {**flight_figures(s, fl), "sent": sent, "received": received}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--rate", type=float, default=10000.0, help="datagrams/s in all")
    ap.add_argument("--sources", type=int, default=4)
    ap.add_argument("--json", action="store_true")
    ns = ap.parse_args()
    runs: dict[str, list[dict[str, Any]]] = {"clean": [], "flooded": []}
    with tempfile.TemporaryDirectory(prefix="flood-") as tmp:
        s = Session(Path(tmp), overrides={("server.phaselock", "lost_timeout_ms"): 200.0})
        try:
            s.start_emulator("nominal")
            s.start_server()
            s.wait_ready(60.0)
            for i in range(ns.pairs):
                for kind in ("clean", "flooded"):
                    flood = Flood(s.address, s.ctl_cfg.secret, rate=ns.rate, seconds=5.5,
                                  sources=ns.sources) if kind == "flooded" else None
                    r = one_flight(s, flood)
                    runs[kind].append(r)
                    print(f"pair {i + 1}/{ns.pairs} {kind}: " + ", ".join(
                        f"{k} {r[k]:.4g}" for k in FIGURES) + f", {r['final_mode']}, "
                        f"{r['received']} of {r['sent']} datagrams read", file=sys.stderr)
        finally:
            s.close()
    load = Path("/proc/loadavg").read_text().split()[:3]
    med = {kind: {k: float(np.median([r[k] for r in rs])) for k in FIGURES}
           for kind, rs in runs.items()}
    if ns.json:
        print(json.dumps({"median": med, "runs": runs, "loadavg": load}))
        return 0
    print(f"| figure (median of {ns.pairs}) | clean | flooded | flooded / clean |")
    print("|---|---|---|---|")
    for k in FIGURES:
        c, f = med["clean"][k], med["flooded"][k]
        print(f"| {k} | {c:.4g} | {f:.4g} | {f / c if c else float('nan'):.2f} |")
    print(f"\nload average at the end: {' / '.join(load)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
