"""bench/host_witness.py: the kernel's accounting of where a thread's time went."""

from __future__ import annotations

import os
import sys
import threading
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "bench"))

from host_witness import Explained, HostWitness, read_schedstat, read_steal

pytestmark = pytest.mark.skipif(not Path(f"/proc/{os.getpid()}/schedstat").exists(),
                                reason="no schedstat in /proc")


def test_counters_read() -> None:
    run, wait, cpu = read_schedstat(os.getpid(), threading.get_native_id())
    assert run > 0 and wait >= 0 and 0 <= cpu < (os.cpu_count() or 1)
    steal = read_steal()
    assert steal.shape == (os.cpu_count(),) and (steal >= 0).all()


def test_own_work_and_blocking_are_not_the_hosts() -> None:
    """A thread that computes or sleeps through a 'stall' did it itself: what is left of the
    stall after run-queue wait and steal is at least its own CPU time (or its sleep), less the
    sampling edges, however loaded the machine is."""
    w = HostWitness(os.getpid(), threading.get_native_id(), period=0.001).start()
    try:
        time.sleep(0.02)
        t0, c0 = time.monotonic(), time.thread_time()
        while time.thread_time() < c0 + 0.04:  # 40 ms of this thread's own CPU time
            pass
        t1 = time.monotonic()
        time.sleep(0.1)  # blocked
        t2 = time.monotonic()
        time.sleep(0.02)
    finally:
        w.stop()
    assert w.error is None and w.samples > 20
    busy, slept = w.explained(t0, t1), w.explained(t1, t2)
    assert busy is not None and slept is not None
    assert busy.window >= t1 - t0 and slept.window >= t2 - t1
    assert busy.unexplained > 0.03, busy
    assert slept.unexplained > 0.06, slept


def test_no_samples_around_a_span() -> None:
    w = HostWitness(os.getpid())
    assert w.explained(0.0, 1.0) is None
    e = Explained(t0=1.0, t1=1.05, wait=0.01, steal=0.03, window=0.06)
    assert e.unexplained == pytest.approx(0.01)
    assert Explained(t0=1.0, t1=1.01, wait=0.0, steal=0.02, window=0.02).unexplained == 0.0
