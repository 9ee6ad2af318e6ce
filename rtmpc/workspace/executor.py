"""Executors for parallel offline work (Monte-Carlo tubes, demonstrations).

`get_executor(spec)` returns a concurrent.futures.Executor:
- None or "process": a process pool with one worker per core ("process:N" for N workers);
- "serial": runs each task at submission in this process (tests, debugging);
- "tcp://HOST:PORT": a dask.distributed cluster through its scheduler at that address.
Tasks must be picklable top-level functions; their randomness comes from seeds derived with
numpy.random.SeedSequence by the caller, so results do not depend on the executor.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable
from concurrent.futures import Executor, Future, ProcessPoolExecutor
from typing import Any


class SerialExecutor(Executor):
    """Runs every submitted call immediately, in order, in the calling process."""

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future[Any]:
        fut: Future[Any] = Future()
        try:
            fut.set_result(fn(*args, **kwargs))
        except BaseException as exc:  # delivered through the future, as a pool would
            fut.set_exception(exc)
        return fut


class DaskExecutor(Executor):
    """A dask.distributed Client behind the Executor interface; closes the client on shutdown."""

    def __init__(self, address: str) -> None:
        from distributed import Client  # start-up: 1 s to import, only with a dask address

        self.client = Client(address)
        self._inner = self.client.get_executor(pure=False)

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future[Any]:
        return self._inner.submit(fn, *args, **kwargs)

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        self._inner.shutdown(wait=wait)
        self.client.close()


def get_executor(spec: str | None = None) -> Executor:
    """An executor for `spec` (see the module docstring); ValueError names a bad spec."""
    if spec is None or spec == "process":
        return ProcessPoolExecutor(max_workers=os.cpu_count() or 1,
                                   mp_context=multiprocessing.get_context("spawn"))
    if spec == "serial":
        return SerialExecutor()
    if spec.startswith("process:"):
        try:
            n = int(spec.split(":", 1)[1])
        except ValueError:
            n = 0
        if n < 1:
            raise ValueError(f"executor {spec!r}: expected process:N with N >= 1")
        return ProcessPoolExecutor(max_workers=n, mp_context=multiprocessing.get_context("spawn"))
    if spec.startswith("tcp://"):
        return DaskExecutor(spec)
    raise ValueError(f"executor {spec!r}: expected serial, process, process:N or tcp://HOST:PORT")
