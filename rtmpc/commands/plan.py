"""`rtmpc plan TRAJ... | --all [--out DIR]`: plan references and write NAME.npz + NAME.png.

TRAJ is a library name (configs/trajectories/NAME.toml) or a path to a trajectory TOML file.
Without --out the files go to runs/plan-<config hash>/ (hash of rtmpc, robot and actuator
configs). A reference that leaves X_ref / U_ref is refused: the command prints why and exits 1.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from tqdm import tqdm

from protocol import ConfigError
from robot_model import DEFAULT_ACTUATORS_TOML, DEFAULT_ROBOT_TOML
from rtmpc.problem import DEFAULT_RTMPC_TOML, ReferenceViolation
from rtmpc.reference import (
    LIBRARY_DIR,
    file_hash,
    library_names,
    library_path,
    plan_file,
    write_reference,
)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("plan", help="plan references from the trajectory library",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("traj", nargs="*", metavar="TRAJ", help="library name or trajectory TOML")
    p.add_argument("--all", action="store_true", help="every trajectory of the library")
    p.add_argument("--out", type=Path, default=None, help="output directory")
    p.add_argument("--dt", type=float, default=0.005, help="control step (s), default 0.005")
    p.add_argument("--no-plot", action="store_true", help="skip the PNG plots")
    p.add_argument("--library", type=Path, default=None, help="trajectory directory")
    p.add_argument("--rtmpc-config", type=Path, default=DEFAULT_RTMPC_TOML)
    p.add_argument("--robot-config", type=Path, default=DEFAULT_ROBOT_TOML)
    p.add_argument("--actuators-config", type=Path, default=DEFAULT_ACTUATORS_TOML)
    p.set_defaults(func=run)


def _resolve(items: list[str], use_all: bool, library: Path | None) -> list[Path]:
    lib = library or LIBRARY_DIR
    names = list(items)
    if use_all:
        names += library_names(lib)
    paths = []
    for n in names:
        p = Path(n)
        paths.append(p if p.suffix == ".toml" and p.is_file() else library_path(n, lib))
    return paths


def run(args: argparse.Namespace) -> int:
    try:
        paths = _resolve(args.traj, args.all, args.library)
    except ConfigError as exc:
        print(f"rtmpc plan: {exc}")
        return 2
    if not paths:
        print("rtmpc plan: give TRAJ names or --all")
        return 2
    cfgs = [Path(args.rtmpc_config), Path(args.robot_config), Path(args.actuators_config)]
    out = args.out or Path("runs") / f"plan-{file_hash(cfgs)}"
    failed = 0
    rows = []
    bar = tqdm(paths, desc="plan", unit="traj")
    for path in bar:
        bar.set_postfix_str(path.stem)
        try:
            planned = plan_file(path, args.dt, args.robot_config, args.actuators_config,
                                args.rtmpc_config)
        except (ConfigError, ReferenceViolation, ValueError, RuntimeError) as exc:
            tqdm.write(f"{path.stem}: REFUSED: {exc}")
            failed += 1
            continue
        written = write_reference(planned, out, plot=not args.no_plot)
        s = planned.stats
        rows.append((path.stem, s, written[0]))
    print(f"{'trajectory':<18}{'T (s)':>7}{'seg (s)':>8}{'v max':>8}{'v seg':>8}{'a max':>8}"
          f"{'tilt':>7}{'rate':>7}{'F/mg':>12}")
    print(f"{'':<18}{'':>7}{'':>8}{'(cm/s)':>8}{'mean':>8}{'(m/s2)':>8}{'(deg)':>7}"
          f"{'(deg/s)':>7}{'min-max':>12}")
    for name, s, _ in rows:
        f0, f1 = s["thrust_range_mg"]
        print(f"{name:<18}{s['duration_s']:>7.2f}{s['segment_s']:>8.2f}"
              f"{100 * s['max_speed']:>8.1f}{100 * s['segment_mean_speed']:>8.1f}"
              f"{s['max_accel']:>8.2f}{s['max_body_angle_deg']:>7.1f}{s['max_rate_dps']:>7.0f}"
              f"{f0:>6.2f}-{f1:<5.2f}")
    print(f"wrote {len(rows)} reference(s) to {out}")
    return 1 if failed else 0
