"""`hil results`: rewrite docs/RESULTS.md from the sweep directory (hil.results)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from hil.results import DOCS, generated_note, write_results
from hil.sweep import DEFAULT_SWEEP


def register(subparsers: Any) -> argparse.ArgumentParser:
    g: argparse.ArgumentParser = subparsers.add_parser(
        "results", help="write docs/RESULTS.md from the sweep directory")
    g.add_argument("--out", type=Path, default=DEFAULT_SWEEP, help="sweep directory")
    g.add_argument("--docs", type=Path, default=DOCS)
    g.set_defaults(func=run)
    return g


def run(ns: argparse.Namespace) -> int:
    path = write_results(ns.out, ns.docs, generated=generated_note())
    print(f"results: {path}")
    return 0
