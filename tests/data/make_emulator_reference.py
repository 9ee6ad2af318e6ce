"""Record the reference digest of tests/plant_emulator/test_core.py.

    .venv/bin/python tests/data/make_emulator_reference.py [--package NAME] [--path DIR]

Runs every case of `tests.plant_emulator.test_core.fly` with the plant emulator package NAME
(default plant_emulator; a copy of another version importable from DIR under its own name
serves to record that version) and writes tests/data/emulator_fastpath_reference.npz.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent.parent
sys.path.insert(0, str(ROOT))

from tests.plant_emulator.test_core import CASES, REFERENCE, fly  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--package", default="plant_emulator")
    ap.add_argument("--path", default=None, help="directory to import the package from")
    ap.add_argument("--out", type=Path, default=REFERENCE)
    args = ap.parse_args()
    if args.path is not None:
        sys.path.insert(0, args.path)
    arrays: dict[str, np.ndarray] = {}
    for case in CASES:
        for key, val in fly(case, args.package).items():
            arrays[f"{case}/{key}"] = val
    np.savez_compressed(args.out, **arrays)  # type: ignore[arg-type]
    print(f"{args.out}: {args.out.stat().st_size} bytes")


if __name__ == "__main__":
    main()
