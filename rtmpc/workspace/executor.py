"""Executors for parallel offline work (Monte-Carlo tubes, demonstrations).

`get_executor(spec)` returns a concurrent.futures.Executor:
- None or "process": a process pool with one worker per core ("process:N" for N workers);
- "serial": runs each task at submission in this process (tests, debugging);
- "dask" or "dask:N": a dask.distributed LocalCluster started here (one single-threaded
  worker process per core, or N), closed with the executor;
- "tcp://HOST:PORT": a dask.distributed cluster through its scheduler at that address (one
  started by `dask scheduler` / `dask worker`, or by dask-jobqueue on a SLURM cluster:
  docs/imitation.md, "Running on a cluster").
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
    """A dask.distributed Client behind the Executor interface; closes the client (and the
    LocalCluster it started, when `address` is None) on shutdown."""

    def __init__(self, address: str | None, workers: int | None = None) -> None:
        from distributed import Client, LocalCluster  # start-up: 1 s, only with dask

        self.cluster = None
        if address is None:
            self.cluster = LocalCluster(n_workers=workers or os.cpu_count() or 1,
                                        threads_per_worker=1, processes=True,
                                        dashboard_address=None)
            self.client = Client(self.cluster)
        else:
            self.client = Client(address)
        self._inner = self.client.get_executor(pure=False)

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future[Any]:
        return self._inner.submit(fn, *args, **kwargs)

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        self._inner.shutdown(wait=wait)
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()


def _workers(spec: str) -> int:
    """N of "KIND:N" (ValueError unless N >= 1)."""
    kind, _, n = spec.partition(":")
    if not n.isdigit() or int(n) < 1:
        raise ValueError(f"executor {spec!r}: expected {kind}:N with N >= 1")
    return int(n)


def get_executor(spec: str | None = None) -> Executor:
    """An executor for `spec` (see the module docstring); ValueError names a bad spec."""
    if spec is None or spec == "process":
        return ProcessPoolExecutor(max_workers=os.cpu_count() or 1,
                                   mp_context=multiprocessing.get_context("spawn"))
    if spec == "serial":
        return SerialExecutor()
    if spec.startswith("process:"):
        return ProcessPoolExecutor(max_workers=_workers(spec),
                                   mp_context=multiprocessing.get_context("spawn"))
    if spec == "dask":
        return DaskExecutor(None)
    if spec.startswith("dask:"):
        return DaskExecutor(None, _workers(spec))
    if spec.startswith("tcp://"):
        return DaskExecutor(spec)
    raise ValueError(f"executor {spec!r}: expected serial, process, process:N, dask, dask:N "
                     "or tcp://HOST:PORT")
