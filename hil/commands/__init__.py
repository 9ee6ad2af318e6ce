"""Subcommands of `hil`: each module here defines `register(subparsers)` (see hil.cli)."""
