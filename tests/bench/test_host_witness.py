"""bench/host_witness.py: the kernel's accounting of where a thread's time went."""

from __future__ import annotations

import os
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from protocol import REPO

sys.path.insert(0, str(REPO / "bench"))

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


def _rows(pauses: list[tuple[float, float]], period: float = 0.002,
          ) -> list[tuple[float, int, int, int, np.ndarray, int]]:
    """Witness samples every `period` s from t = 10 s, with (pause s, process run s over it)
    inserted in turn every 50 samples; the watched thread neither waits nor loses steal."""
    rows, t, proc = [], 10.0, 0
    for k in range(50 * (len(pauses) + 1)):
        rows.append((t, 0, 0, 0, np.zeros(2), proc))
        if k % 50 == 49 and k // 50 < len(pauses):
            pause, ran = pauses[k // 50]
            t += period + pause
            proc += int(ran * 1e9)
        else:
            t += period
            proc += int(0.3 * period * 1e9)  # its usual duty
    return rows


def _span_of(rows: list[tuple[float, int, int, int, np.ndarray, int]], n: int) -> tuple[float,
                                                                                      float]:
    """The n-th inserted pause (s, host time), a little inside its bracketing samples."""
    k = 50 * n + 49
    return rows[k][0] + 0.0005, rows[k + 1][0] - 0.0005


@pytest.mark.parametrize("fifo", [True, False])
def test_a_lapse_of_the_witness_is_the_hosts_unless_the_process_held_every_cpu(fifo: bool,
                                                                             ) -> None:
    """Two CPUs. 22 ms pauses of a SCHED_FIFO witness over which the process ran 1 ms (the host
    froze both) or 22 ms (one CPU frozen while charging its time to the process's thread on it:
    the witness would have been pushed to the other CPU had it been free) are the host's; one
    over which the process ran 44 ms, both CPUs, is the process's own (it kept the witness
    off). A witness without SCHED_FIFO proves nothing (ordinary load delays it)."""
    w = HostWitness(12345)
    w.fifo = fifo
    w._rows = _rows([(0.022, 0.001), (0.022, 0.022), (0.022, 0.044)])
    froze, charged, busy = (w.explained(*_span_of(w._rows, n)) for n in range(3))
    assert froze is not None and charged is not None and busy is not None
    for e in (froze, charged, busy):
        assert e.t1 - e.t0 > 0.020 and e.pause == pytest.approx(0.022, abs=1e-9)
    assert busy.pause_ran == pytest.approx(0.044)
    assert busy.lapse == 0.0 and busy.unexplained > 0.020
    if fifo:
        for e in (froze, charged):
            assert e.lapse > 0.018 and e.unexplained < 0.004, e
    else:
        for e in (froze, charged):
            assert e.lapse == 0.0 and e.unexplained > 0.020


def test_the_witness_asks_for_sched_fifo() -> None:
    w = HostWitness(os.getpid(), sched_fifo=1).start()
    time.sleep(0.02)
    w.stop()
    assert w.error is None and w.samples > 2
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    except (PermissionError, OSError):
        granted = False
    else:
        granted = True
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    assert w.fifo == granted
