"""Subcommands of `rtmpc`: each module here defines `register(subparsers)` (see rtmpc.cli)."""
