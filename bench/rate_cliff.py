"""The saccade at low feedback rates, lockstep: where the shipped policy stops flying.

The HIL sweep stops at the paper's lowest rate (50 Hz); this flies the shipped saccade policy
with its tube monitor on a scenario (`nominal` by default) at the rates given, the same seeds
at each (the policy and its tube updated at the rate, the UKF at 1 kHz, as the paper's
experiment). With `--extra-delay-ms`, the same grid once per extra loop delay: the scenario's
actuator delay (the paper's simulation t_d on the filtered forces) lengthened by each value.

    .venv/bin/python bench/rate_cliff.py [--rates 1000 50 40 33 25 20] [--seeds 5]
        [--scenario nominal] [--extra-delay-ms 0] [--out docs/results/rate_cliff.md]
    .venv/bin/python bench/rate_cliff.py --rates 1000 500 200 100 50 \
        --extra-delay-ms 0 2.5 5 7.5 10 12.5 15 --out docs/results/rate_delay.md

Prints one row per (extra delay, rate): flights that met the issue's success test, RMS
position over the maneuver segment (mean over the successful flights, per flight), tube
exits; and writes the same table as Markdown.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import tempfile
import time
from pathlib import Path

from tqdm import tqdm

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from flight_server.core import build_core  # noqa: E402
from hil import DEFAULT_CONFIG  # noqa: E402
from hil.evaluate import fly  # noqa: E402
from plant_emulator import DEFAULT_SCENARIOS_DIR, load_scenario  # noqa: E402
from protocol import load_policy, load_reference  # noqa: E402


def delayed_scenario(scenario: str, extra_s: float, folder: Path) -> str:
    """A scenario file in `folder` extending `scenario` with its actuator delay + extra_s
    (s); the scenario's own name when extra_s is 0."""
    if extra_s == 0.0:
        return scenario
    base = load_scenario(scenario)
    parent = Path(scenario) if scenario.endswith(".toml") else \
        DEFAULT_SCENARIOS_DIR / f"{scenario}.toml"
    path = folder / f"{base.name}_plus_{extra_s * 1e3:g}ms.toml"
    path.write_text(f'extends = "{parent.resolve()}"\nname = "{path.stem}"\n'
                    f'description = "{base.name} with {extra_s * 1e3:g} ms more actuator '
                    f'delay"\n\n[actuator]\ndelay = {base.actuator.delay + extra_s!r}\n')
    return str(path)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rates", type=int, nargs="+", default=[1000, 50, 40, 33, 25, 20],
                    metavar="HZ")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--scenario", default="nominal")
    ap.add_argument("--extra-delay-ms", type=float, nargs="+", default=[0.0], metavar="MS")
    ap.add_argument("--out", type=Path, default=REPO / "docs" / "results" / "rate_cliff.md")
    args = ap.parse_args(argv)
    if args.seeds < 1 or any(not 1 <= r <= 1000 for r in args.rates):
        ap.error("--seeds must be >= 1 and every rate in 1..1000 Hz")
    if any(not 0.0 <= d <= 50.0 for d in args.extra_delay_ms):
        ap.error("--extra-delay-ms: every value in 0..50 ms")
    base = load_scenario(args.scenario)  # a bad name fails here, before any flight
    ref = load_reference(REPO / "references" / "saccade.npz")
    pol = load_policy(REPO / "policies" / "saccade.npz")
    grid = len(args.extra_delay_ms) > 1 or args.extra_delay_ms[0] != 0.0
    rows = []
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory() as tmp, \
            tqdm(total=len(args.extra_delay_ms) * len(args.rates) * args.seeds,
                 unit="flight") as bar:
        for extra in args.extra_delay_ms:
            scenario = delayed_scenario(args.scenario, extra * 1e-3, Path(tmp))
            for rate in args.rates:
                ok, rms, exits = [], [], 0
                for s in range(args.seeds):
                    core = build_core(DEFAULT_CONFIG, feedback_rate_hz=rate)
                    m = fly(ref, policy=pol, seed=s, scenario=scenario, core=core).metrics
                    ok.append(bool(m["success"]))
                    rms.append(float(m["rms_position_cm"]))
                    exits += int(m["tube_exits"])
                    bar.update()
                good = [r for r, k in zip(rms, ok, strict=True) if k]
                rows.append((extra, rate, sum(ok),
                             statistics.fmean(good) if good else math.nan, rms, exits))
    lead = "| extra delay (ms) " if grid else ""
    head = (lead + "| rate (Hz) | success | RMS position, successful (cm) | per flight (cm) "
            "| tube exits |\n" + ("|---" if grid else "") + "|---|---|---|---|---|\n")
    body = "".join(
        (f"| {d:g} " if grid else "")
        + f"| {r} | {n}/{args.seeds} | {'-' if math.isnan(m) else f'{m:.2f}'} | "
        + ", ".join("-" if math.isnan(x) else f"{x:.2f}" for x in per) + f" | {e} |\n"
        for d, r, n, m, per, e in rows)
    print(head + body, end="")
    cmd = " ".join(["bench/rate_cliff.py", *(sys.argv[1:] if argv is None else argv)])
    delays = (f" with its actuator delay ({base.actuator.delay * 1e3:g} ms) lengthened by the "
              "extra delay" if grid else "")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        f"Saccade, lockstep, {base.name} scenario{delays}, shipped policy with its tube "
        f"monitor, seeds 0..{args.seeds - 1} (`.venv/bin/python {cmd}`, "
        f"{time.monotonic() - t0:.0f} s). '-': the flight ended before the maneuver "
        "(no RMS).\n\n" + head + body)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
