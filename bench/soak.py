"""Soak: repeated saccades against the emulator, real processes on loopback, for minutes.

    .venv/bin/python bench/soak.py                 # 10 minutes (default)
    .venv/bin/python bench/soak.py --minutes 2 --json
    .venv/bin/python bench/soak.py --no-docs       # do not rewrite docs/benchmarks.md
    .venv/bin/python bench/soak.py --controller baseline

One flight server and one plant emulator (nominal scenario) run for the whole soak; the
operator loop arms, flies `saccade` (controller nn when policies/saccade.npz exists, else
baseline; --controller chooses), waits for LANDED, disarms and starts again; a flight that
does not land (killed, tipped over) is counted and the emulator restarted with a fresh
robot at the start point. Measured: tick lateness (every tick
of the flight log), DAC cycles applied / late / missed (the emulator's counters), the RSS of
both processes (sampled every few seconds; "flat" = the growth over the second half of the
soak), the flight log's completeness (every tick run is in the log: rows + skipped ticks =
span) and the flights' outcomes. Prints a table (or --json), and writes the "Soak" section
of docs/benchmarks.md with the command, the figures and the host's load average.

The harness is bench/session.py's `Session`. The table and the docs section are written by
bench/reports.py.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # bench's modules, also with -m
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # the packages, uninstalled too

from figures import tick_continuity
from flood import add_worker_arguments, run_worker
from procstat import rss_kb
from reports import soak_table, update_soak_docs
from session import END_MODES, Session

from flight_server.client import NoReply
from hil import FlightError, base_mode
from plant_emulator import read_truth
from protocol import REPO, read_flight_log
from realtime import percentile_summary


def _slope_kb_per_min(t: list[float], v: list[int]) -> float | None:
    """The slope (kB/min) of a line fitted to RSS samples `v` (kB) at times `t` (s)."""
    if len(t) < 3:
        return None
    a = np.polyfit(np.asarray(t) / 60.0, np.asarray(v, dtype=float), 1)
    return float(a[0])


def soak(minutes: float, workdir: Path, say: Any = print, controller: str = "auto"
         ) -> dict[str, Any]:
    """Fly saccades for `minutes` in run folder `workdir`; the figures as one dict.

    say: where the progress lines go. controller: "nn", "baseline" or "auto".
    """
    if controller == "auto":
        controller = "nn" if (REPO / "policies" / "saccade.npz").exists() else "baseline"
    sess = Session(workdir)
    flights: list[dict[str, Any]] = []
    summaries: list[dict[str, Any] | None] = []
    rss: dict[str, list[int]] = {"server": [], "emulator": []}
    rss_t: list[float] = []
    load: list[float] = []
    t0 = time.monotonic()
    error = None
    try:
        sess.start_emulator("nominal")
        sess.start_server()
        sess.wait_ready(60.0)
        end = t0 + 60.0 * minutes
        next_sample = 0.0
        while time.monotonic() < end:
            try:
                fl = sess.fly("saccade", controller)
            except (FlightError, NoReply) as exc:  # e.g. the host froze a process
                if sess.server is not None and sess.server.poll() is not None:
                    raise
                emu_gone = sess.emulator is not None and sess.emulator.proc.poll() is not None
                say(f"flight {len(flights) + 1} failed: {exc}"
                    + (" (the emulator process ended: restarted)" if emu_gone else ""))
                flights.append({"t_fly": time.monotonic(), "final": "ERROR",
                                "error": str(exc)[:300], "emulator_ended": emu_gone})
                time.sleep(1.0)
                try:
                    if sess.mode() not in END_MODES:
                        sess.ctl("kill")
                except (FlightError, NoReply):
                    pass
                summaries.append(sess.stop_emulator())
                sess.restart_emulator("nominal")
                continue
            flights.append({"t_fly": fl.t_fly, "final": fl.final_mode,
                            "modes": fl.polled_modes})
            now = time.monotonic()
            if now >= next_sample:
                next_sample = now + 5.0
                assert sess.server is not None and sess.emulator is not None
                a, b = rss_kb(sess.server.pid), rss_kb(sess.emulator.proc.pid)
                if a is not None and b is not None:
                    rss["server"].append(a)
                    rss["emulator"].append(b)
                    rss_t.append(now - t0)
                    load.append(os.getloadavg()[0])
            say(f"{(now - t0) / 60:5.1f} min  flight {len(flights):3d}: {fl.final_mode}  "
                f"rss server {rss['server'][-1] if rss['server'] else '-'} kB, emulator "
                f"{rss['emulator'][-1] if rss['emulator'] else '-'} kB, load "
                f"{os.getloadavg()[0]:.1f}")
            if fl.final_mode != "LANDED":
                # a fresh robot at the start point (a killed flight may leave it tipped over)
                summaries.append(sess.stop_emulator())
                sess.restart_emulator("nominal")
        st_final = sess.status()
        summaries.append(sess.stop_emulator())
        code = sess.stop_server()
    except Exception as exc:  # report what was measured
        error = f"{type(exc).__name__}: {exc}"
        st_final, code = {}, None
        say(f"soak stopped: {error}")
    finally:
        sess.close()
    wall = time.monotonic() - t0
    log = read_flight_log(sess.flight_log)
    t = log.ticks["t"]
    late = log.ticks["tick_late_us"]
    modes = log.ticks["mode"]
    flying = np.array([base_mode(m) not in ("IDLE", "ARMED", "LANDED", "KILLED")
                       for m in modes])
    cont = tick_continuity(t, late)
    last_status = log.status[-1] if log.status else {}
    skipped = int((last_status.get("tick") or {}).get("skipped", 0))
    half = len(rss_t) // 2
    done = [x for x in summaries if x]
    truth_rows = None
    try:
        truth_rows = int(read_truth(sess.emulators[0].truth)["t"].size)
    except Exception:
        pass
    out: dict[str, Any] = {
        "minutes": round(wall / 60.0, 2),
        "controller": controller,
        "flights": len(flights),
        "landed": sum(f["final"] == "LANDED" for f in flights),
        "outcomes": {m: sum(f["final"] == m for f in flights)
                     for m in sorted({f["final"] for f in flights})},
        "ticks": int(t.size),
        "tick_late_us": {
            **percentile_summary(late),
            "over_1ms": int(np.sum(late > 1000.0)),
            "over_1ms_flying": int(np.sum(late[flying] > 1000.0)),
            "max_flying": float(late[flying].max()) if flying.any() else None,
        },
        "log": {"complete": log.complete, "rows": cont["rows"], "span": cont["span"],
                "missing": cont["missing"], "skipped_by_scheduler": skipped,
                "status_tick_count": (last_status.get("tick") or {}).get("count"),
                "truth_samples": truth_rows},
        "dac": {k: sum(int((x.get("dac") or {}).get(k, 0)) for x in done)
                for k in ("cycles", "applied", "late", "missed")} if done else None,
        "watchdog_trips": sum(int(x["watchdog"]["trips"]) for x in done) if done else None,
        "emulator_runs": len(done),
        "emulator_crashes": [x["crash"]["reason"] for x in done if x.get("crash")],
        "server_exit": code,
        "rss_kb": {k: {"first": v[0] if v else None, "last": v[-1] if v else None,
                       "max": max(v) if v else None,
                       "slope_second_half_kb_per_min": _slope_kb_per_min(rss_t[half:],
                                                                         v[half:])}
                   for k, v in rss.items()},
        "load_average": {"min": round(min(load), 2) if load else None,
                         "mean": round(float(np.mean(load)), 2) if load else None,
                         "max": round(max(load), 2) if load else None},
        "server_dac_status": st_final.get("dac"),
        "error": error,
        "date": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
    }
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--no-docs", action="store_true", help="leave docs/benchmarks.md alone")
    ap.add_argument("--dir", type=Path, default=REPO / "runs" / "soak")
    ap.add_argument("--controller", default="auto", choices=("auto", "nn", "baseline"),
                    help="auto: nn when policies/saccade.npz exists, else baseline")
    add_worker_arguments(ap, hidden=True)  # bench/flood.py's load generator, run from here
    ns = ap.parse_args(argv)
    if ns.flood_worker:
        return run_worker(ns)

    def say(s: str) -> None:
        print(s, file=sys.stderr, flush=True)

    r = soak(ns.minutes, ns.dir, say, ns.controller)
    cmd = ".venv/bin/python bench/soak.py" + ("" if ns.minutes == 10.0
                                              else f" --minutes {ns.minutes:g}") + (
        "" if ns.controller == "auto" else f" --controller {ns.controller}")
    print(json.dumps(r, default=str) if ns.json else soak_table(r))
    if not ns.no_docs:
        update_soak_docs(r, cmd)
    tl = r["tick_late_us"]
    ok = (r["error"] is None and r["landed"] == r["flights"] and tl["over_1ms_flying"] == 0
          and (r["dac"] or {}).get("missed", 1) == 0)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["main", "soak"]
