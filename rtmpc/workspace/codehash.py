"""Digests of the source code a cached run folder depends on.

A run folder (runs/KIND-NAME-<hash>-s<seed>) is reused when its hash matches; the hash covers
the config files, the reference and the options (rtmpc.workspace.runs.config_hash) and the
source of the packages that compute the run, so a change to that code trains again instead
of silently reusing a stale result. Each stage names what it depends on: the expert's
demonstrations and Monte-Carlo tubes depend on the expert, the problem, the robot model, the
artifacts and the emulator's rig family (EXPERT_CODE); BC on those and the imitation code with
the frame alignment it shares with the server (BC_CODE); a whole training run, whose DAgger
rollouts and selection fly the server core against the emulator, on every package
(TRAIN_CODE). The digest reads every `*.py` file below each path (sorted, with its path
relative to the repository), so a stage is invalidated by any edit to its packages, comments
included: conservative, never stale.
"""

from __future__ import annotations

import hashlib
from functools import lru_cache
from pathlib import Path

from protocol import REPO

EXPERT_CODE = ("rtmpc/expert", "rtmpc/problem", "rtmpc/reference", "robot_model", "protocol",
               "plant_emulator")
"""Packages of an expert demonstration or a Monte-Carlo tube (the family draws rigs)."""
BC_CODE = (*EXPERT_CODE, "rtmpc/imitation", "rtmpc/workspace", "flight_server/control")
"""... and of behaviour cloning on its augmented samples."""
TRAIN_CODE = ("rtmpc", "robot_model", "protocol", "plant_emulator", "flight_server", "hil",
              "realtime")
"""Every package a training run's flights and selection run through."""


def _sources(root: Path, paths: tuple[str, ...]) -> list[Path]:
    files: set[Path] = set()
    for rel in paths:
        p = root / rel
        if p.is_file():
            files.add(p)
        elif p.is_dir():
            files.update(f for f in p.rglob("*.py") if "__pycache__" not in f.parts)
        else:
            raise FileNotFoundError(f"code path {rel!r} is not below {root}")
    return sorted(files)


@lru_cache(maxsize=32)
def code_digest(paths: tuple[str, ...], root: Path = REPO) -> str:
    """sha256 (hex) over the `*.py` files below `paths` (relative to `root`), each with its
    relative path; computed once per process (the code a process runs does not change)."""
    h = hashlib.sha256()
    for f in _sources(root, paths):
        h.update(f.relative_to(root).as_posix().encode() + b"\0")
        h.update(f.read_bytes())
        h.update(b"\0")
    return h.hexdigest()
