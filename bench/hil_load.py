"""`hil run` with busy processes beside it: the flights' outcome and timing under load.

    .venv/bin/python bench/hil_load.py [--load 2] [--rt-priority 30|0] [--repeat 3] \
        [--trajectory saccade] [--controller nn] [--docs]

Starts --load processes that spin (`while True: pass`, bench/tick_gaps.py's) on this 2-core
machine, runs `hil run --trajectory T --controller C --repeat N` (real server and emulator on
loopback; --rt-priority: SCHED_FIFO, each on its own core, as `hil run` does by default; 0:
ordinary scheduling) and prints per flight its success,
RMS position error, tick lateness p99 and the DAC cycles missed (from the run's metrics.json),
with the load average and the other busy processes measured before the hogs start. With
--docs the table is written to docs/results/hil_load.md (rows of earlier runs kept, keyed by
load and scheduling).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from procstat import machine_load

from hil.live import DEFAULT_RT_PRIORITY
from protocol import REPO

HOG = "while True: pass"
DOC = REPO / "docs" / "results" / "hil_load.md"
ROWS = DOC.with_suffix(".json")


def fly(ns: argparse.Namespace, out: Path) -> dict[str, Any]:
    """One `hil run` beside ns.load hogs: its metrics.json and what the machine ran before."""
    before = machine_load()
    hogs = [subprocess.Popen([sys.executable, "-c", HOG]) for _ in range(ns.load)]
    try:
        cmd = [sys.executable, "-m", "hil.cli", "run", "--trajectory", ns.trajectory,
               "--controller", ns.controller, "--repeat", str(ns.repeat), "--out", str(out)]
        cmd += ["--rt-priority", str(ns.rt_priority)]
        print("$ " + " ".join(cmd[2:]), flush=True)
        subprocess.run(cmd, cwd=REPO, check=False)
    finally:
        for h in hogs:
            h.kill()
        for h in hogs:
            h.wait()
    m = json.loads((out / "metrics.json").read_text())
    return {"metrics": m, "machine": before}


def row(ns: argparse.Namespace, r: dict[str, Any]) -> dict[str, Any]:
    runs = r["metrics"].get("runs") or [r["metrics"]]
    return {
        "key": f"{ns.trajectory}/{ns.controller}/load{ns.load}/fifo{ns.rt_priority}",
        "date": _dt.datetime.now().strftime("%Y-%m-%d %H:%M"),
        "trajectory": ns.trajectory, "controller": ns.controller, "load": ns.load,
        "rt_priority": ns.rt_priority, "load_average": r["machine"].get("load1"),
        "flights": [{k: f.get(k) for k in ("success", "rms_position_cm", "tick_late_p99_us",
                                           "dac_missed", "tube_exits")} for f in runs]}


def _fmt(x: Any, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def render(rows: list[dict[str, Any]]) -> str:
    lines = ["# `hil run` beside busy processes", "",
             "`.venv/bin/python bench/hil_load.py --load N [--rt-priority 0] --repeat 3 "
             "--trajectory saccade --controller nn --docs`: the real server and emulator on "
             "loopback on this 2-core machine, N processes spinning beside them. Per flight: "
             "success, RMS position error (cm), tick lateness p99 (us), DAC cycles missed.", "",
             "| date | trajectory | controller | busy processes | scheduling | load avg before "
             "| success | RMS (cm) | tick late p99 (us) | DAC missed |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        fl = r["flights"]
        ok = sum(bool(f["success"]) for f in fl)
        sched = f"SCHED_FIFO {r['rt_priority']}" if r["rt_priority"] else "default"
        lines.append(
            f"| {r['date']} | {r['trajectory']} | {r['controller']} | {r['load']} | {sched} | "
            f"{_fmt(r['load_average'], '.2f')} | {ok}/{len(fl)} | "
            + ", ".join(_fmt(f["rms_position_cm"], ".2f") for f in fl) + " | "
            + ", ".join(_fmt(f["tick_late_p99_us"], ".0f") for f in fl) + " | "
            + ", ".join(_fmt(f["dac_missed"], "d") for f in fl) + " |")
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--load", type=int, default=2, metavar="N", help="busy processes")
    ap.add_argument("--rt-priority", type=int, default=DEFAULT_RT_PRIORITY, metavar="PRIO",
                    help="SCHED_FIFO priority of server and emulator, each on its own core "
                         "(default: hil run's; 0: ordinary scheduling)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--trajectory", default="saccade")
    ap.add_argument("--controller", default="nn", choices=["nn", "baseline"])
    ap.add_argument("--docs", action="store_true")
    ns = ap.parse_args()
    if ns.load < 0 or ns.repeat < 1 or ns.rt_priority < 0:
        ap.error("--load >= 0, --repeat >= 1 and --rt-priority >= 0")
    with tempfile.TemporaryDirectory(prefix="hil_load-") as d:
        r = row(ns, fly(ns, Path(d) / "run"))
    for k, f in enumerate(r["flights"]):
        print(f"flight {k + 1}: success {f['success']}, rms {f['rms_position_cm']} cm, tick "
              f"late p99 {f['tick_late_p99_us']} us, DAC missed {f['dac_missed']}")
    print(f"load average before: {r['load_average']}")
    if ns.docs:
        rows = json.loads(ROWS.read_text()) if ROWS.exists() else []
        rows = [x for x in rows if x["key"] != r["key"]] + [r]
        ROWS.write_text(json.dumps(rows, indent=1) + "\n")
        DOC.write_text(render(rows))
        print(f"wrote {DOC}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
