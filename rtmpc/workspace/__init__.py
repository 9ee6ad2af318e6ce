"""Where offline work runs and what it writes: executors, run folders, hashes."""

from rtmpc.workspace.executor import (
    DaskExecutor,
    SerialExecutor,
    get_executor,
)
from rtmpc.workspace.runs import (
    CONFIG_FILES,
    config_hash,
    run_dir,
)

__all__ = [
    "CONFIG_FILES",
    "DaskExecutor",
    "SerialExecutor",
    "config_hash",
    "get_executor",
    "run_dir",
]
