"""The saccade at low feedback rates, lockstep: where the shipped policy stops flying.

The HIL sweep stops at the paper's lowest rate (50 Hz); this flies the shipped saccade policy
with its tube monitor on the `nominal` scenario at the rates given, the same seeds at each
(the policy and its tube updated at the rate, the UKF at 1 kHz, as the paper's experiment).

    .venv/bin/python bench/rate_cliff.py [--rates 1000 50 40 33 25 20] [--seeds 5]
        [--out docs/results/rate_cliff.md]

Prints one row per rate (flights that met the issue's success test, RMS position over the
maneuver segment: mean over the successful flights, per flight, tube exits) and writes the
same table as Markdown.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

from tqdm import tqdm

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from flight_server.core import build_core  # noqa: E402
from protocol.artifacts import load_policy, load_reference  # noqa: E402
from rtmpc.evaluate import fly  # noqa: E402
from rtmpc.lockstep import DEFAULT_CONFIG  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rates", type=int, nargs="+", default=[1000, 50, 40, 33, 25, 20],
                    metavar="HZ")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--out", type=Path, default=REPO / "docs" / "results" / "rate_cliff.md")
    args = ap.parse_args(argv)
    if args.seeds < 1 or any(not 1 <= r <= 1000 for r in args.rates):
        ap.error("--seeds must be >= 1 and every rate in 1..1000 Hz")
    ref = load_reference(REPO / "references" / "saccade.npz")
    pol = load_policy(REPO / "policies" / "saccade.npz")
    rows = []
    t0 = time.monotonic()
    with tqdm(total=len(args.rates) * args.seeds, unit="flight") as bar:
        for rate in args.rates:
            ok, rms, exits = [], [], 0
            for s in range(args.seeds):
                core = build_core(DEFAULT_CONFIG, feedback_rate_hz=rate)
                m = fly(ref, policy=pol, seed=s, core=core).metrics
                ok.append(bool(m["success"]))
                rms.append(float(m["rms_position_cm"]))
                exits += int(m["tube_exits"])
                bar.update()
            good = [r for r, k in zip(rms, ok, strict=True) if k]
            rows.append((rate, sum(ok), statistics.fmean(good) if good else math.nan, rms, exits))
    head = ("| rate (Hz) | success | RMS position, successful (cm) | per flight (cm) "
            "| tube exits |\n|---|---|---|---|---|\n")
    body = "".join(
        f"| {r} | {n}/{args.seeds} | {'-' if math.isnan(m) else f'{m:.2f}'} | "
        + ", ".join("-" if math.isnan(x) else f"{x:.2f}" for x in per) + f" | {e} |\n"
        for r, n, m, per, e in rows)
    print(head + body, end="")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        "Saccade, lockstep, nominal scenario, shipped policy with its tube monitor, seeds 0.."
        f"{args.seeds - 1} (`.venv/bin/python bench/rate_cliff.py`, "
        f"{time.monotonic() - t0:.0f} s). '-': the flight ended before the maneuver "
        "(no RMS).\n\n" + head + body)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
