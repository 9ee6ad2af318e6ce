"""What the bench reads of its real processes and of the host they share.

The harnesses of bench/session.py and bench/hover_rig.py both use these: a process's output
file, its memory and CPU time, whether the server's status says it is ready to fly, and
what else keeps the host's CPUs busy.
"""

from __future__ import annotations

import contextlib
import os
import re
import time
from pathlib import Path
from typing import Any

import psutil


def read_output(path: Path) -> str:
    """The text a process wrote to its output file, or "" when there is none yet."""
    try:
        return path.read_text(errors="replace")
    except OSError:
        return ""


def tail(path: Path, n: int = 15) -> str:
    """The last `n` lines of a process's output file."""
    return "\n".join(read_output(path).splitlines()[-n:])


def rss_kb(pid: int) -> int | None:
    """The resident set size of process `pid` (kB), or None when it is gone."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    m = re.search(r"VmRSS:\s+(\d+) kB", text)
    return int(m.group(1)) if m else None


def cpu_seconds(pid: int) -> float:
    """CPU time (s) used so far by process `pid`: user plus system, all threads."""
    t = psutil.Process(pid).cpu_times()
    return float(t.user + t.system)


def is_ready(status: dict[str, Any], *, lost_ok: bool = False) -> bool:
    """Whether a server status has a healthy estimate and a phase-locked DAC.

    lost_ok: also when the DAC-sync stream is flagged lost.
    """
    dac = status.get("dac") or {}
    return bool((status.get("estimate") or {}).get("healthy") and dac.get("locked")
                and (lost_ok or not dac.get("lost")))


def machine_load() -> dict[str, Any]:
    """The 1-min load average and the other busy processes (they share the 2 cores)."""
    others = []
    me = os.getpid()
    procs = list(psutil.process_iter(["pid", "name", "cmdline"]))
    for p in procs:
        with contextlib.suppress(psutil.Error):
            p.cpu_percent(None)
    time.sleep(0.5)
    for p in procs:
        with contextlib.suppress(psutil.Error):
            c = p.cpu_percent(None)
            if p.pid != me and c > 5.0:
                others.append(round(c))
    return {"load1": round(os.getloadavg()[0], 2), "busy_processes_cpu_pct": others}


__all__ = ["cpu_seconds", "is_ready", "machine_load", "read_output", "rss_kb", "tail"]
