"""`hil score LOG --trajectory NAME [--out DIR]`: a flight's metrics from its server log alone.

The paper's flight metrics (docs/architecture.md, "Flight metrics") from the log's mocap poses
against the library reference, over the same maneuver segments as `hil run`, with its plots
(flown path from mocap). What a lab uses for real flights: no truth log is read.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from hil.metrics import aggregate
from hil.plots import plot_flight, plot_path
from hil.run import default_rate_hz, format_table, load_library_reference
from hil.score import controller_of, score_log
from protocol import CONFIG_DIR, ConfigError, DecodeError, load_toml


def register(subparsers: Any) -> argparse.ArgumentParser:
    r: argparse.ArgumentParser = subparsers.add_parser(
        "score", help="a flight's metrics from its server log (mocap poses, no truth)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    r.add_argument("log", type=Path, metavar="LOG", help="server flight log (MCAP)")
    r.add_argument("--trajectory", required=True, help="library trajectory flown (references/)")
    r.add_argument("--out", type=Path, help="folder for metrics.json and the plots")
    r.add_argument("--estimator-config", type=Path, default=CONFIG_DIR / "estimator.toml",
                   help="its [ukf] latency_s: the lab's measured Vicon latency")
    r.add_argument("--scenario", default="lab", help="label of where it was flown")
    r.set_defaults(func=run)
    return r


def run(ns: argparse.Namespace) -> int:
    try:
        ref = load_library_reference(ns.trajectory)
        latency = float(load_toml(ns.estimator_config)["ukf"]["latency_s"])
        scored = score_log(ns.log, ref, latency)
        controller = controller_of(ns.log)
    except (FileNotFoundError, ConfigError, DecodeError, KeyError, ValueError) as exc:
        print(f"hil score: {exc}", file=sys.stderr)
        return 2
    metrics = aggregate([scored.metrics], trajectory=ns.trajectory, scenario=ns.scenario,
                        controller=controller, rate_hz=float(default_rate_hz()))
    metrics["source"] = "mocap"
    metrics["log"] = str(ns.log)
    print(format_table(metrics))
    if ns.out is not None:
        out = Path(ns.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "metrics.json").write_text(json.dumps(metrics, indent=2, default=str) + "\n")
        title = f"{ns.trajectory}, {ns.scenario}, {controller} (from mocap: {ns.log.name})"
        plot_flight(ref, [scored.run], out / "flight.png", title)
        plot_path(ref, [scored.run], out / "path.png", title)
        print(f"metrics: {out / 'metrics.json'}")
        print(f"plot: {out / 'flight.png'}\nplot: {out / 'path.png'}")
    return 0 if metrics["success"] else 1
