"""Reference artifacts by name: the shipped file, or planned from the library."""

from __future__ import annotations

from pathlib import Path

from protocol import REPO, ReferenceArtifact, load_reference
from rtmpc.reference.planner import plan_named


def resolve_reference(traj: str, references: Path = REPO / "references") -> ReferenceArtifact:
    """A reference artifact from a path, references/NAME.npz, or planned from the library."""
    p = Path(traj)
    if p.suffix == ".npz" or p.exists():
        return load_reference(p)
    shipped = references / f"{traj}.npz"
    if shipped.exists():
        return load_reference(shipped)

    return plan_named(traj).artifact
