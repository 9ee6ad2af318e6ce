"""Which files a piece of code opens: a spy on `open` for the tests that prove a command never
reads a truth file."""

from __future__ import annotations

import builtins
import io
from typing import Any

import pytest


def record_opens(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """The list every later `open` (builtins and io) appends its file to, as a string."""
    opened: list[str] = []
    real_open = io.open

    def spy(file: Any, *a: Any, **k: Any) -> Any:
        opened.append(str(file))
        return real_open(file, *a, **k)

    monkeypatch.setattr(io, "open", spy)
    monkeypatch.setattr(builtins, "open", spy)
    return opened
