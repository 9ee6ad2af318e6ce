"""Where offline work runs and what it writes: executors, run folders, hashes."""

from rtmpc.workspace.codehash import (
    BC_CODE,
    EXPERT_CODE,
    TRAIN_CODE,
    code_digest,
)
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
    "BC_CODE",
    "CONFIG_FILES",
    "EXPERT_CODE",
    "TRAIN_CODE",
    "DaskExecutor",
    "SerialExecutor",
    "code_digest",
    "config_hash",
    "get_executor",
    "run_dir",
]
