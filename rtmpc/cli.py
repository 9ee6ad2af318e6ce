"""`rtmpc` command line: one subcommand per module of the rtmpc.commands package.

Every module `rtmpc/commands/NAME.py` that defines `register(subparsers)` adds its own
subcommand (plan, expert, tube, train, eval, sweep, ...): `register` calls
`subparsers.add_parser(...)` and sets `func=handler` with `handler(args) -> int`. Adding a
command is adding a module; this file does not change.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

import rtmpc.commands as commands_pkg
from hil.cli import add_commands


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rtmpc",
        description="Offline RTMPC pipeline: reference generator, NMPC expert, tube, "
                    "imitation learning, evaluation.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    add_commands(sub, commands_pkg)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return 2
    return int(func(args))


if __name__ == "__main__":
    sys.exit(main())
