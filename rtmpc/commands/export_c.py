"""`rtmpc export-c POLICY --out DIR`: the policy as dependency-free C99 with its check harness.

DIR gets the float32 and q15 (fixed-point) policy, the harness and its Makefile
(firmware/policy/), the generated policy_data.{h,c}, and flight.bin: the policy's inputs and
outputs over a lockstep flight of the NumPy runtime (REF, default references/NAME.npz; seed
and scenario below). `make -C DIR check` then runs the C on that flight on the host and under
QEMU on a Cortex-M4F and a Cortex-M0, compares with Python and counts instructions per
update, ending with one JSON line (docs/embedded.md). With --check this command runs it.
"""

from __future__ import annotations

import argparse
import subprocess
from pathlib import Path

from protocol import REPO, DecodeError, load_policy, load_reference
from rtmpc.embedded import export_c


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("export-c", help="export a policy as C99 with its check harness",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("policy", type=Path, metavar="POLICY", help="policy artifact (.npz)")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--reference", type=Path, default=None,
                   help="reference flown for the recording (default references/NAME.npz)")
    p.add_argument("--seed", type=int, default=0, help="emulator seed of the flight")
    p.add_argument("--scenario", default="nominal", help="emulator scenario of the flight")
    p.add_argument("--check", action="store_true", help="run `make -C DIR check` after")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        art = load_policy(args.policy)
        ref_path = args.reference or REPO / "references" / f"{art.name}.npz"
        ref = load_reference(ref_path)
    except (OSError, DecodeError) as exc:
        print(f"rtmpc export-c: {exc}")
        return 2
    if ref.name != art.name:
        print(f"rtmpc export-c: reference {ref.name!r} is not policy {art.name!r}'s")
        return 2
    try:
        done = export_c(art, ref, args.out, seed=args.seed, scenario=args.scenario)
    except ValueError as exc:
        print(f"rtmpc export-c: {exc}")
        return 1
    m = done.metrics
    print(f"wrote {art.name} ({art.hidden} neurons) to {done.out}: {done.rows} recorded "
          f"updates (flight seed {args.seed}, {args.scenario}: success {m['success']}, "
          f"RMS {m['rms_position_cm']:.2f} cm)")
    if args.check:
        return subprocess.run(["make", "-C", str(done.out), "check"], check=False).returncode
    print(f"check it with: make -C {done.out} check")
    return 0
