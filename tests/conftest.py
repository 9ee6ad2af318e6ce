"""Shared fixtures: a seeded random generator and the repository root."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture
def rng() -> np.random.Generator:
    """A fresh, seeded generator per test (deterministic)."""
    return np.random.default_rng(20240611)


@pytest.fixture
def repo_root() -> Path:
    return REPO_ROOT
