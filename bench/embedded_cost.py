"""Benchmark (not a test): instructions per policy update on Cortex-M, by network size.

    .venv/bin/python bench/embedded_cost.py [--out runs/embedded] [--json]

For each saccade policy of the size sweep (policies/saccade_h8 ... _h64 and the 128-neuron
policies/saccade.npz) it runs `rtmpc export-c` into OUT/NAME and `make -C OUT/NAME check`
(host, then QEMU: float32 on a Cortex-M4F mps2-an386, q15 on a Cortex-M0 micro:bit, each
also the other way round), and prints per size the instructions per update that QEMU
counted, the paper's cost model n^2 + 17n, and the errors against the NumPy runtime.
Instruction counts do not depend on the host's load (QEMU counts executed instructions).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from protocol import load_policy, load_reference  # noqa: E402
from rtmpc.embedded import export_c  # noqa: E402

POLICIES = ("saccade_h8", "saccade_h16", "saccade_h32", "saccade_h64", "saccade")


def measure(name: str, out: Path) -> dict:
    art = load_policy(ROOT / "policies" / f"{name}.npz")
    export_c(art, load_reference(ROOT / "references" / f"{art.name}.npz"), out / name)
    subprocess.run(["make", "-s", "-C", str(out / name), "check"], check=True,
                   stdout=subprocess.DEVNULL)
    return json.loads((out / name / "build" / "report.json").read_text())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "embedded")
    ap.add_argument("--json", action="store_true", help="print the reports as JSON lines")
    args = ap.parse_args()
    reports = [measure(n, args.out) for n in POLICIES]
    if args.json:
        for r in reports:
            print(json.dumps(r))
        return 0
    base = reports[0]
    print(f"{'n':>4} {'n^2+17n':>8} {'ratio':>6} | {'M4F f32':>9} {'ratio':>6} "
          f"{'M4F q15':>9} | {'M0 q15':>9} {'ratio':>6} {'M0 f32':>10} | "
          f"{'f32 rel':>8} {'q15 abs':>8}")
    for r in reports:
        n = r["hidden"]
        model = n * n + 17 * n
        print(f"{n:>4} {model:>8} {model / base['cost_model_n2_17n']:>6.1f} | "
              f"{r['instructions_per_update_m4']:>9} "
              f"{r['instructions_per_update_m4'] / base['instructions_per_update_m4']:>6.1f} "
              f"{r['instructions_per_update_m4_q15']:>9} | "
              f"{r['instructions_per_update_m0']:>9} "
              f"{r['instructions_per_update_m0'] / base['instructions_per_update_m0']:>6.1f} "
              f"{r['instructions_per_update_m0_f32']:>10} | "
              f"{r['max_rel_err_float32']:>8.1e} {r['max_abs_err_fixed']:>8.1e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
