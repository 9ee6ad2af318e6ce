"""Primitives chained in one flight through the real processes: take off, fly A, B, C from
hover without landing in between, a `fly` the server must refuse, then land.

    .venv/bin/python bench/primitives_flight.py [--names saccade flip circle] [--repeats N]
                                                [--controller nn|baseline] [--json]

One flight server and one plant emulator (nominal scenario, emulator seed 1 + repeat) on
127.0.0.1 (bench/session.py). Each repeat: arm, takeoff, wait for HOVER; for each name `fly
NAME`, wait until TRACKING(NAME) has ended and the robot hovers again; then a `fly` of a name
the library does not hold (it must be refused and the robot must stay in HOVER); `land`,
wait for LANDED. Per primitive, from the server's flight log (the estimate against the
reference position the core flew, `ref_p`, in TRACKING): RMS and largest position error (cm),
duration (s), and whether it ended in HOVER with no fallback (RECOVERY) on the way. The
truth log of the emulator gives the same RMS from the true position (`rms_true_cm`).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # bench's modules, also with -m
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # the packages, uninstalled too

from session import Session

from plant_emulator import read_truth
from protocol import REPO, read_flight_log


def wait_tracking_done(sess: Session, name: str, timeout: float) -> list[str]:
    """Poll until the mode leaves TRACKING(name) (after entering it); the modes seen."""
    seen: list[str] = []
    end = time.monotonic() + timeout
    entered = False
    while time.monotonic() < end:
        m = str(sess.status().get("mode", "?"))
        if not seen or seen[-1] != m:
            seen.append(m)
        base = m.split("(")[0]
        if m.startswith(f"TRACKING({name}"):
            entered = True
        elif (entered and base != "TRACKING") or base in ("RECOVERY", "LANDING", "LANDED",
                                                          "KILLED"):
            return seen
        time.sleep(0.05)
    raise TimeoutError(f"{name}: still {seen[-1] if seen else '?'} after {timeout:.0f} s")


def primitive_metrics(log_path: Path, truth_path: Path | None) -> list[dict[str, Any]]:
    """Per TRACKING(...) stretch of the flight log: name, duration, RMS / max error (cm)."""
    log = read_flight_log(log_path)
    t = log.ticks["t"]
    modes = log.ticks["mode"]
    est = log.ticks["est_p"]
    ref = log.ticks["ref_p"]
    truth = None
    if truth_path is not None and truth_path.exists():
        tr = read_truth(truth_path)   # on the host's monotonic clock, as the server's log
        order = np.argsort(tr["t"])
        truth = (tr["t"][order], tr["p"][order])
    out: list[dict[str, Any]] = []
    k, n = 0, len(t)
    while k < n:
        m = str(modes[k])
        if not m.startswith("TRACKING("):
            k += 1
            continue
        j = k
        while j < n and str(modes[j]) == m:
            j += 1
        sl = slice(k, j)
        ok = np.all(np.isfinite(ref[sl]), axis=1)
        err = np.linalg.norm(est[sl][ok] - ref[sl][ok], axis=1)
        after = str(modes[j]) if j < n else "?"
        row = {"name": m[len("TRACKING("):-1], "duration_s": round(float(t[j - 1] - t[k]), 3),
               "rms_cm": round(100 * float(np.sqrt(np.mean(err ** 2))), 3) if err.size else None,
               "max_cm": round(100 * float(err.max()), 3) if err.size else None,
               "then": after}
        if truth is not None and err.size:
            tt, tp = truth
            pt = np.stack([np.interp(t[sl][ok], tt, tp[:, i]) for i in range(3)], axis=1)
            row["rms_true_cm"] = round(100 * float(np.sqrt(np.mean(
                np.sum((pt - ref[sl][ok]) ** 2, axis=1)))), 3)
        out.append(row)
        k = j
    return out


def one_flight(sess: Session, names: list[str], controller: str, say: Any) -> dict[str, Any]:
    sess.to_armed()
    sess.ctl("takeoff")
    sess.wait_mode({"HOVER"}, 20.0)
    flown: list[dict[str, Any]] = []
    for name in names:
        time.sleep(1.0)   # settle in the hover (the server checks it too)
        ok, res = sess.request("fly", {"name": name, "controller": controller})
        if not ok:
            flown.append({"name": name, "accepted": False, "error": str(res)})
            say(f"  fly {name}: refused: {res}")
            break
        seen = wait_tracking_done(sess, name, 60.0)
        end = seen[-1]
        fallback = any(s.startswith("RECOVERY") for s in seen)
        flown.append({"name": name, "accepted": True, "modes": seen,
                      "success": end.startswith("HOVER") and not fallback})
        say(f"  fly {name}: {' -> '.join(seen)}")
        if not end.startswith("HOVER"):
            break
    refused = None
    if flown and flown[-1].get("success"):
        ok, res = sess.request("fly", {"name": "no_such_primitive", "controller": controller})
        time.sleep(0.5)
        refused = {"refused": not ok, "reply": str(res), "mode_after": sess.mode()}
        say(f"  fly no_such_primitive: {'refused' if not ok else 'ACCEPTED'} ({res}); "
            f"mode {refused['mode_after']}")
    if sess.mode() not in ("LANDED", "KILLED", "IDLE"):
        sess.ctl("land")
    final = sess.wait_mode({"LANDED", "KILLED"}, 30.0)
    return {"primitives": flown, "refused_fly": refused, "final": final}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--names", nargs="+", default=["saccade", "flip", "circle"])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--controller", choices=("nn", "baseline"), default="nn")
    ap.add_argument("--workdir", type=Path, default=REPO / "runs" / "primitives-flight")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    results = []
    for r in range(args.repeats):
        sess = Session(args.workdir / f"r{r}")
        try:
            sess.start_emulator("nominal", seed=1 + r)
            sess.start_server()
            sess.wait_ready(60.0)
            print(f"repeat {r + 1}/{args.repeats}", flush=True)
            res = one_flight(sess, args.names, args.controller, print)
            sess.stop_emulator()
            sess.stop_server()
        finally:
            sess.close()
        emu = sess.emulators[-1] if sess.emulators else None
        res["metrics"] = primitive_metrics(sess.flight_log, emu.truth if emu else None)
        for row in res["metrics"]:
            print(f"  {row['name']:10s} {row['duration_s']:6.2f} s  RMS {row['rms_cm']} cm "
                  f"(true {row.get('rms_true_cm')}), max {row['max_cm']} cm, then {row['then']}")
        ok = (len(res["primitives"]) == len(args.names)
              and all(p.get("success") for p in res["primitives"])
              and bool(res["refused_fly"] and res["refused_fly"]["refused"]
                       and res["refused_fly"]["mode_after"] == "HOVER")
              and res["final"] == "LANDED")
        res["success"] = ok
        print(f"  -> {'success' if ok else 'FAILED'} (final {res['final']})", flush=True)
        results.append(res)
    n_ok = sum(r["success"] for r in results)
    print(f"{n_ok} of {len(results)} flights: {' '.join(args.names)} chained from hover, a "
          "refused fly, landed")
    if args.json:
        print(json.dumps(results, indent=2, default=str))
    return 0 if n_ok == len(results) else 1


if __name__ == "__main__":
    raise SystemExit(main())
