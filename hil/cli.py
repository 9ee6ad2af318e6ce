"""hil: hardware-in-the-loop flights of the real flight server against the plant emulator.

    hil run --trajectory NAME --scenario NAME --controller nn|baseline [--rate HZ]
            [--policy PATH] [--hidden N] [--repeat N] [--out DIR] [--seed N]
    hil sweep [--repeats 5] [--only ID...] [--force] [--controllers nn[,baseline]]
    hil results            # rewrite docs/RESULTS.md from the sweep directory
"""

from __future__ import annotations

import argparse
import datetime as _dt
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path

from hil.live import DEFAULT_RT_PRIORITY
from protocol import REPO

DEFAULT_SWEEP = REPO / "runs" / "hil" / "sweep"
DOCS = REPO / "docs"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hil", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True, metavar="COMMAND")
    r = sub.add_parser("run", help="fly one experiment (N repeats), metrics and plots")
    r.add_argument("--trajectory", required=True, help="library trajectory (references/)")
    r.add_argument("--scenario", default="nominal", help="configs/scenarios/NAME.toml")
    r.add_argument("--controller", choices=("nn", "baseline"), default="nn")
    r.add_argument("--rate", type=int, help="feedback rate (Hz): 1000, 500, 330, 200, ...")
    r.add_argument("--policy", type=Path, help="policy artifact (default policies/NAME.npz)")
    r.add_argument("--hidden", type=int, help="hidden size: policies/NAME_hN.npz")
    r.add_argument("--repeat", type=int, default=1, help="flights, each with its own seed")
    r.add_argument("--seed", type=int, default=1, help="emulator seed of the first flight")
    r.add_argument("--out", type=Path, help="run folder (default runs/hil/NAME-...)")
    r.add_argument("--rt-priority", type=int, default=DEFAULT_RT_PRIORITY,
                   help="SCHED_FIFO priority of server and emulator, each on its own core "
                        "(0: ordinary scheduling)")
    s = sub.add_parser("sweep", help="the paper's experiments, then docs/RESULTS.md")
    s.add_argument("--repeats", type=int, default=5)
    s.add_argument("--only", nargs="+", metavar="ID", help="experiment ids, groups (rate, "
                   "delay_rate, hidden, robust, library) or fnmatch patterns, e.g. "
                   "lib_*_baseline")
    s.add_argument("--force", action="store_true", help="fly experiments already done")
    s.add_argument("--controllers", default="nn",
                   help="who flies the rate and robustness experiments: nn, baseline or "
                        "nn,baseline (the library is flown by both)")
    s.add_argument("--seed", type=int, default=1)
    s.add_argument("--out", type=Path, default=DEFAULT_SWEEP, help="sweep directory")
    s.add_argument("--docs", type=Path, default=DOCS, help="where RESULTS.md goes")
    s.add_argument("--list", action="store_true", help="list the experiments and exit")
    g = sub.add_parser("results", help="write docs/RESULTS.md from the sweep directory")
    g.add_argument("--out", type=Path, default=DEFAULT_SWEEP, help="sweep directory")
    g.add_argument("--docs", type=Path, default=DOCS)
    return p


def _say(s: str) -> None:
    print(s, file=sys.stderr, flush=True)


def _cmd_run(ns: argparse.Namespace) -> int:
    from hil.live import FlightError
    from hil.run import Experiment, format_table, run_experiment

    if ns.repeat < 1:
        print("hil run: --repeat must be >= 1", file=sys.stderr)
        return 2
    if ns.controller == "baseline" and (ns.policy or ns.hidden):
        print("hil run: --policy / --hidden need --controller nn", file=sys.stderr)
        return 2
    exp = Experiment(ns.trajectory, ns.scenario, ns.controller, ns.rate, ns.policy, ns.hidden,
                     ns.repeat, ns.seed, ns.rt_priority)
    out = ns.out
    if out is None:
        stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        out = REPO / "runs" / "hil" / f"{ns.trajectory}-{ns.scenario}-{ns.controller}-{stamp}"
    command = shlex.join(["hil", "run", "--trajectory", ns.trajectory, "--scenario",
                          ns.scenario, "--controller", ns.controller, "--repeat",
                          str(ns.repeat), "--seed", str(ns.seed)]
                         + (["--rate", str(ns.rate)] if ns.rate else [])
                         + (["--policy", str(ns.policy)] if ns.policy else [])
                         + (["--hidden", str(ns.hidden)] if ns.hidden else []))
    try:
        metrics = run_experiment(exp, out, _say, command)
    except (FileNotFoundError, FlightError) as exc:
        print(f"hil run: {exc}", file=sys.stderr)
        return 2
    print(format_table(metrics))
    print(f"metrics: {Path(out) / 'metrics.json'}")
    for name in ("flight.png", "path.png"):
        if (Path(out) / name).exists():
            print(f"plot: {Path(out) / name}")
    return 0 if metrics["success"] else 1


def _cmd_sweep(ns: argparse.Namespace) -> int:
    from hil.results import write_results
    from hil.sweep import run_sweep, select, sweep_items

    ctrls = tuple(c.strip() for c in ns.controllers.split(",") if c.strip())
    if not ctrls or any(c not in ("nn", "baseline") for c in ctrls):
        print(f"hil sweep: --controllers must name nn and/or baseline, got {ns.controllers!r}",
              file=sys.stderr)
        return 2
    items = select(sweep_items(ns.repeats, ctrls, ns.seed), ns.only)
    if ns.list:
        for it in items:
            print(f"{it.id:32s} {it.exp.trajectory} {it.exp.scenario} {it.exp.controller}"
                  + (f" {it.exp.rate_hz} Hz" if it.exp.rate_hz else "")
                  + (f" h{it.exp.hidden}" if it.exp.hidden else ""))
        return 0
    command = f"hil sweep --repeats {ns.repeats}" + \
        (f" --controllers {ns.controllers}" if ctrls != ("nn",) else "")
    run_sweep(ns.out, items, force=ns.force, progress=_say, command=command)
    path = write_results(ns.out, ns.docs, command, _stamp())
    print(f"results: {path}")
    return 0


def _stamp() -> str:
    return f"Generated {_dt.datetime.now().isoformat(timespec='minutes')} on this machine."


def _cmd_results(ns: argparse.Namespace) -> int:
    from hil.results import write_results

    path = write_results(ns.out, ns.docs, generated=_stamp())
    print(f"results: {path}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    ns = build_parser().parse_args(argv)
    if ns.cmd == "run":
        return _cmd_run(ns)
    if ns.cmd == "sweep":
        return _cmd_sweep(ns)
    return _cmd_results(ns)


if __name__ == "__main__":
    sys.exit(main())
