"""Every format that crosses a process boundary. Pure codecs, no sockets.

Each decoder raises `DecodeError` (and nothing else) on bad input, with a short reason
that says what was wrong.
"""

from protocol.errors import DecodeError

__all__ = ["DecodeError"]
