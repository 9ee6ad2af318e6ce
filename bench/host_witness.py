"""Where a process's time went while it did not run: the kernel's own accounting, sampled.

A `HostWitness` thread samples, every `period` s, the scheduler counters of one thread of
another process (`/proc/PID/task/TID/schedstat`: ns on a CPU, ns runnable but waiting for one)
and the host's per-CPU steal time (`/proc/stat`, time the hypervisor ran something else on
that virtual CPU). Over a stall [t0, t1] of that thread (CLOCK_MONOTONIC s, the clock of the
flight log) `explained(t0, t1)` is the part the kernel or the hypervisor kept it off a CPU:
run-queue wait plus the steal on the CPU it last ran on, or else the witness's own lapse.

The witness thread (in another process, asking for a sample every `period`) runs SCHED_FIFO at
the watched process's priority: no ordinary load delays it, and a CPU busy with one of the
watched process's threads hands it over to the other CPU at once (the scheduler pushes a
woken real-time thread to a CPU running something of lower priority). So where it was kept
from sampling, no CPU was available to it: either the watched process held every CPU (its
threads together ran about ncpu x the lapse), or the host took CPUs away. A lapse over which
the process ran less than (ncpu - 1/2) x the lapse is the host's. (A vCPU the hypervisor takes
away without reporting steal looks like this; the guest even charges the frozen time to the
thread that was running on it, the watched one included.) Without SCHED_FIFO the lapse counts
for nothing. What is left over is the process's own doing (its code ran, or it blocked, e.g.
on a write).

Resolution: schedstat in ns; steal in the kernel's USER_HZ ticks (10 ms), so a stolen span is
known to within one tick.
"""

from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass

import numpy as np

USER_HZ = float(os.sysconf("SC_CLK_TCK")) if hasattr(os, "sysconf") else 100.0


@dataclass(frozen=True)
class Explained:
    """Of a stall [t0, t1] (s): run-queue wait and steal (s) over the samples around it."""

    t0: float
    t1: float
    wait: float
    steal: float
    window: float  # span of the bracketing samples (s), >= t1 - t0
    lapse: float = 0.0  # the witness's own longest pause inside [t0, t1] that the host caused (s)
    pause: float = 0.0  # the witness's longest pause between samples in the window (s)
    pause_ran: float = 0.0  # CPU time of the process's threads together over that pause (s)

    @property
    def unexplained(self) -> float:
        """The stall's part that neither run-queue wait and steal nor the host's lapse of the
        witness covers (s)."""
        return max(0.0, (self.t1 - self.t0) - max(self.wait + self.steal, self.lapse))


def read_schedstat(pid: int, tid: int | None = None) -> tuple[int, int, int]:
    """(ns on a CPU, ns waiting on a run queue, CPU it last ran on) of a thread."""
    tid = pid if tid is None else tid
    base = f"/proc/{pid}/task/{tid}"
    with open(f"{base}/schedstat") as f:
        run, wait, _slices = (int(x) for x in f.read().split())
    with open(f"{base}/stat") as f:
        s = f.read()
    cpu = int(s[s.rindex(")") + 2:].split()[36])  # field 39, "processor"
    return run, wait, cpu


def process_run_ns(pid: int) -> int:
    """ns on a CPU of all threads of a process together (threads that ended aside)."""
    total = 0
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{tid}/schedstat") as f:
                total += int(f.read().split()[0])
        except (OSError, ValueError, IndexError):  # the thread ended meanwhile
            continue
    return total


def read_steal() -> np.ndarray:
    """Steal time per CPU (s) since boot, from /proc/stat."""
    out: list[float] = []
    with open("/proc/stat") as f:
        for line in f:
            if line.startswith("cpu") and line[3].isdigit():
                fields = line.split()
                out.append(int(fields[8]) / USER_HZ if len(fields) > 8 else 0.0)
    return np.array(out)


class HostWitness:
    """Samples a thread's schedstat and the per-CPU steal in a daemon thread.

    pid: the process; tid: its thread to watch (default the main thread); period: s;
    sched_fifo: SCHED_FIFO priority the sampling thread asks for (give the watched process's,
    so that no ordinary load on the machine delays a sample: then only the host, or a real-time
    thread of at least that priority on every CPU, can); `fifo` tells whether the OS granted it.
    """

    def __init__(self, pid: int, tid: int | None = None, period: float = 0.002,
                 sched_fifo: int | None = None) -> None:
        self.pid = pid
        self.sched_fifo = sched_fifo
        self.fifo = False
        self.tid = pid if tid is None else tid
        self.period = period
        # (host s, thread run ns, thread wait ns, CPU, steal per CPU s, process run ns)
        self._rows: list[tuple[float, int, int, int, np.ndarray, int]] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: str | None = None

    def start(self) -> HostWitness:
        self._thread = threading.Thread(target=self._run, name="host-witness", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def _run(self) -> None:
        if self.sched_fifo is not None and hasattr(os, "sched_setscheduler"):
            try:  # 0: this thread (Linux schedules threads)
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.sched_fifo))
                self.fifo = True
            except (PermissionError, OSError):
                self.fifo = False
        while not self._stop.is_set():
            try:
                run, wait, cpu = read_schedstat(self.pid, self.tid)
                steal = read_steal()
                proc = process_run_ns(self.pid)
            except (OSError, ValueError, IndexError) as exc:  # the process ended
                self.error = str(exc)
                return
            self._rows.append((time.monotonic(), run, wait, cpu, steal, proc))
            time.sleep(self.period)

    @property
    def samples(self) -> int:
        return len(self._rows)

    def explained(self, t0: float, t1: float) -> Explained | None:
        """Run-queue wait and steal over [t0, t1] (s, CLOCK_MONOTONIC), from the last sample
        at or before t0 to the first at or after t1, and the witness's longest pause between
        two samples (clipped to [t0, t1]) over which the process ran less than (ncpu - 1/2)
        times it, where the witness runs SCHED_FIFO (the module docstring); None without
        samples on both sides."""
        rows = self._rows
        ts = np.array([r[0] for r in rows])
        i = int(np.searchsorted(ts, t0, side="right")) - 1
        j = int(np.searchsorted(ts, t1, side="left"))
        if i < 0 or j >= len(rows):
            return None
        a, b = rows[i], rows[j]
        cpus = {a[3], b[3]}  # the CPU it ran on before and after
        steal = max(float(b[4][c] - a[4][c]) for c in cpus if c < len(a[4]))
        ncpu = max(1, len(a[4]))
        lapse = longest = longest_ran = 0.0
        for r0, r1 in zip(rows[i:j], rows[i + 1:j + 1], strict=True):
            pause = r1[0] - r0[0] - self.period  # beyond the sleep it asked for
            ran = (r1[5] - r0[5]) * 1e-9
            if pause > longest:
                longest, longest_ran = pause, ran
            # only a witness no ordinary load can delay tells the host's doing
            if self.fifo and pause > lapse and ran < (ncpu - 0.5) * pause:
                lapse = max(lapse, min(pause, min(t1, r1[0]) - max(t0, r0[0])))
        return Explained(t0=t0, t1=t1, wait=(b[2] - a[2]) * 1e-9, steal=steal,
                         window=b[0] - a[0], lapse=lapse, pause=max(0.0, longest),
                         pause_ran=longest_ran)
