"""The operator's side of the control port: `flightctl`."""

from flight_server.client.flightctl import (
    EXIT_ERROR_REPLY,
    EXIT_NO_REPLY,
    EXIT_OK,
    EXIT_USAGE,
    STATUS_ORDER,
    NoReply,
    build_parser,
    call,
    fmt_value,
    format_list,
    format_mapping,
    format_reply,
    table,
)

__all__ = [
    "EXIT_ERROR_REPLY",
    "EXIT_NO_REPLY",
    "EXIT_OK",
    "EXIT_USAGE",
    "STATUS_ORDER",
    "NoReply",
    "build_parser",
    "call",
    "fmt_value",
    "format_list",
    "format_mapping",
    "format_reply",
    "table",
]
