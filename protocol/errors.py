"""The one error every decoder raises."""

from __future__ import annotations


class DecodeError(ValueError):
    """Input rejected by a decoder. `reason` is a short machine-readable tag for counters."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail
