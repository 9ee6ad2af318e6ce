"""Run folders of the offline pipeline and the hash of the configuration and code they ran
with (rtmpc.workspace.codehash)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np

from protocol import REPO, ReferenceArtifact
from rtmpc.workspace.codehash import TRAIN_CODE, code_digest

CONFIG_FILES = ("configs/rtmpc.toml", "configs/robot.toml", "configs/actuators.toml")


def config_hash(ref: ReferenceArtifact, extra: dict[str, Any],
                code: tuple[str, ...] = TRAIN_CODE) -> str:
    """sha256 (12 hex digits) over the config files, the reference arrays, the options and
    the source of the packages `code` (the stage's own: rtmpc.workspace.codehash)."""
    h = hashlib.sha256()
    h.update(code_digest(code).encode())
    for f in CONFIG_FILES:
        h.update((REPO / f).read_bytes())
    for a in (ref.t, ref.x, ref.u):
        h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    h.update(json.dumps(extra, sort_keys=True).encode())
    return h.hexdigest()[:12]


def run_dir(out: Path, kind: str, name: str, digest: str, seed: int) -> Path:
    d = out / f"{kind}-{name}-{digest}-s{seed}"
    d.mkdir(parents=True, exist_ok=True)
    return d
