"""Where a core's library of references and policies comes from, and reading it."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from protocol import (
    ConfigError,
    DecodeError,
    PolicyArtifact,
    ReferenceArtifact,
    load_policy,
    load_reference,
)


def load_artifacts(ref_dir: Path, pol_dir: Path) -> tuple[dict[str, ReferenceArtifact],
                                                          dict[str, PolicyArtifact]]:
    """Every references/NAME.npz and policies/NAME.npz (a file that fails to decode is an
    error naming it: the operator must know what cannot be flown). Policy files whose stem
    is not their trajectory's name (policies/saccade_h8.npz) are alternatives, not loaded."""
    refs: dict[str, ReferenceArtifact] = {}
    pols: dict[str, PolicyArtifact] = {}
    for path in sorted(ref_dir.glob("*.npz")) if ref_dir.is_dir() else []:
        try:
            art = load_reference(path)
        except DecodeError as exc:
            raise ConfigError(f"{path}: not a valid reference artifact: {exc}") from exc
        refs[art.name] = art
    for path in sorted(pol_dir.glob("*.npz")) if pol_dir.is_dir() else []:
        try:
            pol = load_policy(path)
        except DecodeError as exc:
            raise ConfigError(f"{path}: not a valid policy artifact: {exc}") from exc
        if path.stem != pol.name:
            # an alternative policy for pol.name (e.g. saccade_h8.npz of the size sweep):
            # flown only when named explicitly (build_core(policy_override=...))
            continue
        pols[pol.name] = pol
    return refs, pols


@dataclasses.dataclass(frozen=True)
class ArtifactSources:
    """Where a core's library comes from: the references and policies folders, and the
    policy artifact flown instead of the shipped one for its trajectory (or None)."""

    references: Path
    policies: Path
    policy_override: Path | None = None

    def load(self) -> tuple[dict[str, ReferenceArtifact], dict[str, PolicyArtifact]]:
        """Every artifact, read now (ConfigError naming the file that cannot be read)."""
        refs, pols = load_artifacts(self.references, self.policies)
        if self.policy_override is not None:
            try:
                pol = load_policy(self.policy_override)
            except DecodeError as exc:
                raise ConfigError(f"{self.policy_override}: not a valid policy artifact: "
                                  f"{exc}") from exc
            except OSError as exc:
                raise ConfigError(f"{self.policy_override}: {exc.strerror or exc}") from exc
            pols[pol.name] = pol
        return refs, pols
