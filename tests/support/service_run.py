"""Run a FlightService in this process while an operator thread talks to it with flightctl."""

from __future__ import annotations

import asyncio
import io
import os
import signal
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from flight_server.client import flightctl


def flightctl_run(cfg: Path, *argv: str) -> tuple[int, str, str]:
    """`flightctl --config cfg ARGV...` in this process: (exit code, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    code = flightctl.main(["--config", str(cfg), "--timeout", "0.3", *argv], out, err)
    return code, out.getvalue(), err.getvalue()


def serve_while(svc: Any, operator: Callable[[], None], timeout: float) -> int:
    """Run `svc` on uvloop while `operator` runs in a thread; the operator's end sends
    SIGINT, which stops the service. Returns the service's exit code."""
    import uvloop

    def drive() -> None:
        try:
            operator()
        finally:
            os.kill(os.getpid(), signal.SIGINT)

    t = threading.Thread(target=drive, daemon=True)
    t.start()
    code = uvloop.run(asyncio.wait_for(svc.run(), timeout))
    t.join(5.0)
    return int(code)
