"""Real-time settings of a process: scheduling policy, memory locking, a frozen gc."""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import logging
import os
from typing import Any, Protocol

log = logging.getLogger(__name__)


class RealtimeSettings(Protocol):
    """What `apply_realtime` reads: CPU affinity (empty: unchanged), a SCHED_FIFO priority
    (1-99, 0 for the default policy) and whether to lock memory."""

    @property
    def cpus(self) -> tuple[int, ...]: ...

    @property
    def sched_fifo_priority(self) -> int: ...

    @property
    def lock_memory(self) -> bool: ...


MCL_CURRENT = 1
MCL_FUTURE = 2


def apply_realtime(cfg: RealtimeSettings) -> dict[str, Any]:
    """Apply affinity / SCHED_FIFO / mlockall as configured; report what took effect."""
    status: dict[str, Any] = {"cpus": None, "sched_fifo": False, "mlockall": False}
    if cfg.cpus:
        try:
            os.sched_setaffinity(0, set(cfg.cpus))
            status["cpus"] = sorted(os.sched_getaffinity(0))
        except (OSError, AttributeError) as exc:
            log.info("CPU affinity %s not applied: %s", cfg.cpus, exc)
    if cfg.sched_fifo_priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(cfg.sched_fifo_priority))
            status["sched_fifo"] = True
        except (OSError, AttributeError) as exc:
            log.info("SCHED_FIFO %d not applied: %s", cfg.sched_fifo_priority, exc)
    if cfg.lock_memory:
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
            if libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
                status["mlockall"] = True
            else:
                log.info("mlockall not applied: %s", os.strerror(ctypes.get_errno()))
        except OSError as exc:
            log.info("mlockall not applied: %s", exc)
    return status


def freeze_gc() -> None:
    """Collect once, move every surviving object to the permanent generation, stop auto gc."""
    gc.collect()
    gc.freeze()
    gc.disable()
