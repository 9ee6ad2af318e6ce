"""Real-time hover benchmark (not a test): the real `flight-server` against `plant-emulator`.

    .venv/bin/python bench/realtime_hover.py [--seconds 60] [--sched-fifo PRIO]
        [--scenario nominal] [--json] [--no-docs] [--keep DIR]

Both programs run as separate processes on free loopback ports with a temporary copy of
configs/emulator.toml. Through the control port: wait for a healthy estimate, arm, take
off, hover `--seconds`, land, disarm; SIGINT both. The figures come from the server's flight
log (every tick: lateness and compute time), its final status (mocap-to-DAC latency, DAC
counters), the emulator's truth log (position error against the hover point) and summary,
and psutil (CPU of each process during the hover). Tick figures are over the hover window.

`--sched-fifo PRIO` sets [server].sched_fifo_priority = PRIO and starts the emulator under
SCHED_FIFO PRIO - 1 (both fall back to the default policy where the OS refuses), the server
pinned to CPU 1 and the emulator to CPU 0: Linux throttles real-time tasks per CPU (a 50 ms
stall once they use 95 % of a second), and the two together need more than one CPU.
The section "Real-time hover" of docs/benchmarks.md is replaced with the figures (one
sub-section per policy: default / SCHED_FIFO), unless `--no-docs`.
With `--json` the last line of the output is one JSON object with the figures.

The `Rig` class (processes, config, control calls) is also used by
tests/test_service_integration.py.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as _dt
import json
import os
import platform
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from flight_server.client import NoReply, call  # noqa: E402
from flight_server.shell import ControlConfig  # noqa: E402
from hil import free_udp_ports  # noqa: E402
from protocol import FlightLog, read_flight_log  # noqa: E402

BASE_CONFIG = ROOT / "configs" / "emulator.toml"
DOCS = ROOT / "docs" / "benchmarks.md"
SECTION = "Real-time hover"


# --------------------------------------------------------------------------- config


def rewrite_toml(text: str, values: dict[tuple[str, str], str]) -> str:
    """Replace `key = value` lines of a TOML text, per (section, key), keeping comments.

    values: (section header without brackets, key) -> the new value as TOML source.
    Every pair must be found once (KeyError otherwise): a renamed key must not be missed.
    """
    out: list[str] = []
    section = ""
    todo = dict(values)
    line_re = re.compile(r"^(\s*)([A-Za-z0-9_]+)(\s*=\s*)(\"[^\"]*\"|\[[^\]]*\]|[^#\s]+)(.*)$")
    for line in text.splitlines():
        head = re.match(r"^\s*\[([^\]]+)\]", line)
        if head:
            section = head.group(1).strip()
        m = line_re.match(line)
        if m and (section, m.group(2)) in todo:
            new = todo.pop((section, m.group(2)))
            line = f"{m.group(1)}{m.group(2)}{m.group(3)}{new}{m.group(5)}"
        out.append(line)
    if todo:
        raise KeyError(f"not found in the config: {sorted(todo)}")
    return "\n".join(out) + "\n"


def write_config(dst: Path, ports: dict[str, int], log_dir: Path,
                 base: Path = BASE_CONFIG, sched_fifo: int = 0,
                 extra: dict[tuple[str, str], str] | None = None) -> Path:
    """A copy of `base` with loopback ports, absolute [paths] and the log directory."""
    text = base.read_text()
    values: dict[tuple[str, str], str] = {}
    for key, val in re.findall(r"^(\w+)\s*=\s*\"([^\"]*)\"", _section(text, "paths"), re.M):
        p = Path(val)
        values[("paths", key)] = json.dumps(str(p if p.is_absolute()
                                                else (base.parent / p).resolve()))
    for key, port in ports.items():
        values[("network", key)] = json.dumps(f"127.0.0.1:{port}")
    values[("server", "log_dir")] = json.dumps(str(log_dir))
    values[("server", "sched_fifo_priority")] = str(int(sched_fifo))
    values.update(extra or {})
    dst.write_text(rewrite_toml(text, values))
    return dst


def _section(text: str, name: str) -> str:
    m = re.search(rf"^\[{re.escape(name)}\]\s*$(.*?)(?=^\[|\Z)", text, re.M | re.S)
    return m.group(1) if m else ""


# --------------------------------------------------------------------------- relay


class Relay:
    """A UDP forwarder for fault injection: 127.0.0.1:listen -> 127.0.0.1:target.

    `cut()` drops everything until `restore()`. Runs in a thread of the calling process.
    """

    def __init__(self, target: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = int(self.sock.getsockname()[1])
        self.target = ("127.0.0.1", target)
        self.out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.forwarded = 0
        self.dropped = 0
        self._cut = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def cut(self) -> None:
        self._cut.set()

    def restore(self) -> None:
        self._cut.clear()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(65535)
            except (TimeoutError, OSError):
                continue
            if self._cut.is_set():
                self.dropped += 1
                continue
            with contextlib.suppress(OSError):
                self.out.sendto(data, self.target)
                self.forwarded += 1

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self.sock.close()
        self.out.close()


# --------------------------------------------------------------------------- the rig


class ControlError(RuntimeError):
    """The server answered a request with an error."""


@dataclass
class Rig:
    """The emulator and the server as processes on loopback, and their outputs.

    workdir: where the config, logs, truth, summary and process outputs go.
    relay: put UDP relays between the emulator and the server for `mocap` and/or
    `dac_sync` (fault injection with `relays[name].cut()`).
    """

    workdir: Path
    scenario: str = "nominal"
    seed: int = 1
    sched_fifo: int = 0
    relay: tuple[str, ...] = ()
    pin: bool = True
    extra_config: dict[tuple[str, str], str] = field(default_factory=dict)
    config: Path = field(init=False)
    server_config: Path = field(init=False)
    log_path: Path = field(init=False)
    truth_path: Path = field(init=False)
    summary_path: Path = field(init=False)
    relays: dict[str, Relay] = field(default_factory=dict, init=False)
    emulator: subprocess.Popen[bytes] | None = field(default=None, init=False)
    server: subprocess.Popen[bytes] | None = field(default=None, init=False)

    def __post_init__(self) -> None:
        self.workdir.mkdir(parents=True, exist_ok=True)
        names = ("mocap", "dac_command", "dac_sync", "control")
        ports = dict(zip(names, free_udp_ports(4), strict=True))
        self.log_path = self.workdir / "flight.mcap"
        self.truth_path = self.workdir / "truth.mcap"
        self.summary_path = self.workdir / "summary.json"
        server_extra = dict(self.extra_config)
        if self.sched_fifo and self.pin and (os.cpu_count() or 1) >= 2:
            # one CPU each: the kernel throttles real-time tasks per CPU (95 % of each
            # second), and the server and the emulator together need more than one CPU
            server_extra.setdefault(("server", "cpus"), "[1]")
        self.server_config = write_config(self.workdir / "server.toml", ports, self.workdir,
                                          sched_fifo=self.sched_fifo, extra=server_extra)
        emu_ports = dict(ports)
        for name in self.relay:
            r = Relay(ports[name])
            self.relays[name] = r
            emu_ports[name] = r.port
        self.config = write_config(self.workdir / "emulator.toml", emu_ports, self.workdir,
                                   extra=self.extra_config)
        cc = ControlConfig.load(self.server_config)
        self.address = cc.address
        self.secret = cc.secret

    # -- processes ---------------------------------------------------------------------
    def start(self, ready_timeout: float = 30.0) -> dict[str, Any]:
        """Start both processes; return the first status with a healthy estimate and a
        locked DAC phase."""
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        prio = self.sched_fifo
        pin = self.pin and (os.cpu_count() or 1) >= 2

        def emu_rt() -> None:  # runs in the child before exec
            if prio > 1:
                with contextlib.suppress(OSError, AttributeError):
                    if pin:
                        os.sched_setaffinity(0, {0})
                    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio - 1))

        self.emulator = subprocess.Popen(
            [sys.executable, "-m", "plant_emulator.cli", "--config", str(self.config),
             "--scenario", self.scenario, "--seed", str(self.seed),
             "--summary", str(self.summary_path), "--truth", str(self.truth_path)],
            cwd=ROOT, env=env, preexec_fn=emu_rt if prio > 1 else None,
            stdout=(self.workdir / "emulator.out").open("wb"),
            stderr=subprocess.STDOUT)
        self.server = subprocess.Popen(
            [sys.executable, "-m", "flight_server.shell.cli", "--config", str(self.server_config),
             "--log", str(self.log_path), "--log-level", "INFO"],
            cwd=ROOT, env=env, stdout=(self.workdir / "server.out").open("wb"),
            stderr=subprocess.STDOUT)
        end = time.monotonic() + ready_timeout
        st: dict[str, Any] = {}
        while time.monotonic() < end:
            self._check_alive()
            try:
                st = self.ctl("status", timeout=0.3, retries=0)
            except NoReply:
                time.sleep(0.2)
                continue
            if st.get("estimate", {}).get("healthy") and st.get("dac", {}).get("locked"):
                return st
            time.sleep(0.1)
        raise TimeoutError(f"not ready after {ready_timeout} s; last status: "
                           f"{json.dumps(st)[:400]}; server: {self.output('server')[-800:]}")

    def _check_alive(self) -> None:
        for name, p in (("emulator", self.emulator), ("server", self.server)):
            if p is not None and p.poll() is not None:
                raise RuntimeError(f"{name} exited with {p.returncode}: "
                                   f"{self.output(name)[-1500:]}")

    def output(self, name: str) -> str:
        path = self.workdir / f"{name}.out"
        return path.read_text(errors="replace") if path.exists() else ""

    def signal(self, name: str, sig: int = signal.SIGINT) -> None:
        p = self.emulator if name == "emulator" else self.server
        if p is not None and p.poll() is None:
            p.send_signal(sig)

    def wait(self, name: str, timeout: float = 30.0) -> int:
        p = self.emulator if name == "emulator" else self.server
        assert p is not None
        return p.wait(timeout=timeout)

    def stop(self, timeout: float = 30.0) -> tuple[int | None, int | None]:
        """SIGINT the server (it lands if flying), then the emulator; exit codes."""
        codes: list[int | None] = []
        for name in ("server", "emulator"):
            p = self.server if name == "server" else self.emulator
            if p is None:
                codes.append(None)
                continue
            self.signal(name)
            try:
                codes.append(p.wait(timeout=timeout))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
                codes.append(None)
        return codes[0], codes[1]

    def close(self) -> None:
        """Stop whatever still runs (after a failure: SIGINT so the logs are finished, then
        SIGKILL) and the relays."""
        for p in (self.server, self.emulator):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGINT)
                with contextlib.suppress(subprocess.TimeoutExpired):
                    p.wait(timeout=5)
                if p.poll() is None:
                    p.send_signal(signal.SIGINT)  # the server kills on a second signal
                    with contextlib.suppress(subprocess.TimeoutExpired):
                        p.wait(timeout=3)
            if p is not None and p.poll() is None:
                p.kill()
                with contextlib.suppress(subprocess.TimeoutExpired):
                    p.wait(timeout=5)
        for r in self.relays.values():
            r.close()

    # -- control -----------------------------------------------------------------------
    def ctl(self, cmd: str, args: dict[str, Any] | None = None, *, timeout: float = 0.5,
            retries: int = 2) -> dict[str, Any]:
        rep = call(self.address, self.secret, cmd, args, timeout=timeout, retries=retries)
        if not rep.ok:
            raise ControlError(f"{cmd}: {rep.error}")
        return dict(rep.result or {})

    def mode(self) -> str:
        return str(self.ctl("status").get("mode", "")).split("(")[0]

    def wait_mode(self, modes: str | tuple[str, ...], timeout: float,
                  poll: float = 0.1) -> tuple[str, float]:
        """Poll status until the mode is one of `modes`; (mode, monotonic time seen)."""
        want = (modes,) if isinstance(modes, str) else modes
        end = time.monotonic() + timeout
        m = ""
        while time.monotonic() < end:
            self._check_alive()
            m = self.mode()
            if m in want:
                return m, time.monotonic()
            time.sleep(poll)
        raise TimeoutError(f"mode {m!r} after {timeout} s, waiting for {want}")

    def cpu_times(self) -> dict[str, float]:
        """CPU seconds (user + system, all threads) used so far by each process."""
        import psutil

        out: dict[str, float] = {}
        for name, p in (("server", self.server), ("emulator", self.emulator)):
            if p is not None and p.poll() is None:
                t = psutil.Process(p.pid).cpu_times()
                out[name] = float(t.user + t.system)
        return out


@dataclass
class HoverTimeline:
    """Monotonic times (s) of the flight's phases, seen by the operator. failure: why the
    hover did not complete as flown (a watchdog's mode), or None."""

    takeoff: float
    hover: float
    hover_end: float
    landed: float
    cpu_hover: dict[str, float]
    status_hover_end: dict[str, Any]
    failure: str | None = None


def fly_hover(rig: Rig, seconds: float) -> HoverTimeline:
    """arm, takeoff, hover `seconds`, land, disarm through the control port. A watchdog that
    ends the hover early is recorded in `failure` (the figures still cover the flight)."""
    rig.ctl("arm")
    t_takeoff = time.monotonic()
    rig.ctl("takeoff")
    _, t_hover = rig.wait_mode("HOVER", timeout=15.0, poll=0.05)
    cpu0 = rig.cpu_times()
    w0 = time.monotonic()
    failure = None
    while time.monotonic() < t_hover + seconds:
        time.sleep(min(0.5, max(0.0, t_hover + seconds - time.monotonic())))
        m = rig.mode()
        if m != "HOVER":
            st = rig.ctl("status")
            last = (st.get("events") or [{}])[-1]
            failure = (f"left HOVER after {time.monotonic() - t_hover:.1f} s: "
                       f"{last.get('event')} -> {st.get('mode')} ({last.get('why')})")
            break
    cpu1 = rig.cpu_times()
    w1 = time.monotonic()
    st = rig.ctl("status")
    t_end = time.monotonic()
    if failure is None:
        rig.ctl("land")
        _, t_landed = rig.wait_mode("LANDED", timeout=20.0, poll=0.05)
        rig.ctl("disarm")
    else:
        with contextlib.suppress(ControlError, TimeoutError):
            rig.wait_mode(("LANDED", "KILLED", "IDLE"), timeout=20.0, poll=0.05)
        t_landed = time.monotonic()
    cpu = {k: (cpu1[k] - cpu0[k]) / (w1 - w0) for k in cpu1 if k in cpu0}
    return HoverTimeline(t_takeoff, t_hover, t_end, t_landed, cpu, st, failure)


# --------------------------------------------------------------------------- analysis


def hover_point(truth: dict[str, np.ndarray], t_takeoff: float) -> np.ndarray:
    """Where the server holds the hover: the resting position at takeoff plus the
    configured takeoff height (configs/controller.toml [reference])."""
    from flight_server.control import load_controller_config

    rc = load_controller_config(ROOT / "configs" / "controller.toml").reference
    i = int(np.searchsorted(truth["t"], t_takeoff))
    p0 = truth["p"][max(0, min(i, truth["t"].size - 1))]
    return p0 + np.array([0.0, 0.0, rc.takeoff_height])


def percentiles(x: np.ndarray, qs: tuple[float, ...]) -> list[float]:
    return [float(v) for v in np.percentile(x, qs)] if x.size else [float("nan")] * len(qs)


def analyse(log: FlightLog, truth: dict[str, np.ndarray], summary: dict[str, Any],
            tl: HoverTimeline, settle: float = 2.0) -> dict[str, Any]:
    """The benchmark figures (us, cm, fractions of one core)."""
    t = log.ticks["t"]
    w = (t >= tl.hover) & (t <= tl.hover_end)
    late = log.ticks["tick_late_us"][w]
    comp = log.ticks["tick_compute_us"][w]
    dt = np.diff(t[w]) * 1e6
    period_us = 1000.0
    lp50, lp99, lp999 = percentiles(late, (50.0, 99.0, 99.9))
    c50, c99 = percentiles(comp, (50.0, 99.0))
    st = tl.status_hover_end
    tw = (truth["t"] >= tl.hover + settle) & (truth["t"] <= tl.hover_end)
    p_hold = hover_point(truth, tl.takeoff)
    err = truth["p"][tw] - p_hold
    dist = np.linalg.norm(err, axis=1)
    dac_sum = summary.get("dac", {})
    return {
        "seconds": round(tl.hover_end - tl.hover, 2),
        "ticks": int(w.sum()),
        "tick_late_p50_us": round(lp50, 1),
        "tick_late_p99_us": round(lp99, 1),
        "tick_late_p999_us": round(lp999, 1),
        "tick_late_max_us": round(float(late.max()), 1) if late.size else None,
        "overruns": int(np.sum(dt > 1.5 * period_us)),
        "ticks_skipped": int(np.sum(np.maximum(np.round(dt / period_us) - 1, 0))),
        "compute_us_p50": round(c50, 1),
        "compute_us_p99": round(c99, 1),
        "compute_us_max": round(float(comp.max()), 1) if comp.size else None,
        "dac_missed": int(dac_sum.get("missed", -1)),
        "dac_late": int(dac_sum.get("late", -1)),
        "dac_applied": int(dac_sum.get("applied", -1)),
        "dac_phase_err_p99_us": st.get("dac", {}).get("phase_err_p99_us"),
        "mocap_to_dac_p50_us": st.get("latency_us", {}).get("mocap_to_dac_p50"),
        "mocap_to_dac_p99_us": st.get("latency_us", {}).get("mocap_to_dac_p99"),
        "rms_position_cm": round(100 * float(np.sqrt(np.mean(dist**2))), 3),
        "max_position_cm": round(100 * float(dist.max()), 3),
        "cpu_server": round(tl.cpu_hover.get("server", float("nan")), 3),
        "cpu_emulator": round(tl.cpu_hover.get("emulator", float("nan")), 3),
        "server_tick_overruns_all": st.get("tick", {}).get("overruns"),
        "server_gc_collections": st.get("tick", {}).get("gc_collections"),
        "server_realtime": st.get("server", {}).get("realtime"),
        "emulator_send_late_p99_us": summary.get("send_lateness_us", {}).get("p99"),
        "crash": summary.get("crash"),
        "failure": tl.failure,
        "t_hover": tl.hover,
    }


def machine_load() -> dict[str, Any]:
    """The 1-min load average and the other busy processes (they share the 2 cores)."""
    import psutil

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


# --------------------------------------------------------------------------- docs


ROWS = (("tick lateness p50 / p99 / p99.9 / max (us)",
         "{tick_late_p50_us} / {tick_late_p99_us} / {tick_late_p999_us} / {tick_late_max_us}",
         "p99 <= 50, p99.9 <= 500"),
        ("overruns (ticks skipped)", "{overruns} ({ticks_skipped})", "0"),
        ("tick compute p50 / p99 / max (us)",
         "{compute_us_p50} / {compute_us_p99} / {compute_us_max}", ""),
        ("DAC missed / late / applied cycles", "{dac_missed} / {dac_late} / {dac_applied}",
         "0 missed"),
        ("DAC phase error p99 (us)", "{dac_phase_err_p99_us}", ""),
        ("mocap-to-DAC p50 / p99 (us)", "{mocap_to_dac_p50_us} / {mocap_to_dac_p99_us}",
         "p99 <= 1500"),
        ("position error RMS / max (cm)", "{rms_position_cm} / {max_position_cm}", ""),
        ("CPU server / emulator (fraction of one core)", "{cpu_server} / {cpu_emulator}", ""),
        ("flight", "{outcome}", "hover completed, no crash"))


def format_table(r: dict[str, Any]) -> str:
    r = dict(r)
    crash = r.get("crash")
    r["outcome"] = "; ".join(
        [x for x in (r.get("failure"),
                     crash and f"crash ({crash.get('reason')}) at +"
                               f"{crash['t'] - r['t_hover']:.1f} s of hover") if x]
    ) or "completed"
    lines = ["| figure | value | target |", "|---|---|---|"]
    for name, fmt, target in ROWS:
        lines.append(f"| {name} | {fmt.format(**r)} | {target} |")
    return "\n".join(lines)


def update_docs(result: dict[str, Any], command: str, path: Path = DOCS) -> None:
    """Replace this run's sub-section (by policy) of the "Real-time hover" section."""
    policy = "SCHED_FIFO" if result["sched_fifo"] else "default scheduling"
    sub = (f"### {policy}\n\n"
           f"`{command}` on {result['date']} ({result['seconds']} s of hover, "
           f"{result['ticks']} ticks; load average {result['load']['load1']}, other busy "
           f"processes at {result['load']['busy_processes_cpu_pct']} % CPU; "
           f"server real-time settings {json.dumps(result['server_realtime'])}).\n\n"
           f"{format_table(result)}\n")
    text = path.read_text() if path.exists() else "# Benchmarks\n\nEach section names the " \
        "command that regenerates it.\n"
    head = f"## {SECTION}\n"
    m = re.search(rf"^## {re.escape(SECTION)}\n(.*?)(?=^## |\Z)", text, re.M | re.S)
    body = m.group(1) if m else ""
    subs = dict(re.findall(r"^### (.+?)\n(.*?)(?=^### |\Z)", body, re.M | re.S))
    intro = re.split(r"^### ", body, flags=re.M)[0].strip() or INTRO.strip()
    subs[policy] = sub[len(f"### {policy}\n"):]
    order = [k for k in ("default scheduling", "SCHED_FIFO") if k in subs]
    order += [k for k in subs if k not in order]
    new = head + "\n" + intro + "\n\n" + "".join(
        f"### {k}\n{subs[k].rstrip()}\n\n" for k in order)
    if m:
        text = text[:m.start()] + new + text[m.end():]
    else:
        text = text.rstrip() + "\n\n" + new
    path.write_text(text.rstrip() + "\n")


INTRO = """
`bench/realtime_hover.py` flies a hover with the real `flight-server` against
`plant-emulator` (scenario `nominal`) as separate processes on loopback on this 2-core VM,
shared with other jobs. Tick lateness (tick start minus its deadline) and compute time are
from the flight log over the hover window; DAC counters from the emulator's summary
(cycles without a fresh command are *missed*, commands arriving after their cycle started
are *late*); mocap-to-DAC latency (arrival of a pose to the send of the first DAC command
computed from it) from the server's status; position error is the emulator's ground truth
against the hover point, after 2 s of settling. CPU is per process during the hover
(1.0 = one core). Regenerate with the command shown in each sub-section.
"""


# --------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="hover duration (s)")
    ap.add_argument("--sched-fifo", type=int, default=0, metavar="PRIO",
                    help="SCHED_FIFO priority for the server (emulator PRIO - 1); 0: off")
    ap.add_argument("--scenario", default="nominal")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", action="store_true", help="last line: one JSON object")
    ap.add_argument("--no-docs", action="store_true", help="do not update docs/benchmarks.md")
    ap.add_argument("--keep", type=Path, help="keep config, logs and outputs in this folder")
    ns = ap.parse_args(argv)
    workdir = ns.keep or Path(tempfile.mkdtemp(prefix="rt-hover-"))
    rig = Rig(workdir, scenario=ns.scenario, seed=ns.seed, sched_fifo=ns.sched_fifo)
    try:
        rig.start()
        tl = fly_hover(rig, ns.seconds)
        codes = rig.stop()
    finally:
        rig.close()
    load = machine_load()
    summary = json.loads(rig.summary_path.read_text())
    from plant_emulator import read_truth

    r = analyse(read_flight_log(rig.log_path), read_truth(rig.truth_path), summary, tl)
    r.update(sched_fifo=ns.sched_fifo, scenario=ns.scenario, exit_codes=list(codes),
             date=_dt.datetime.now().strftime("%Y-%m-%d %H:%M"), load=load,
             host=f"{platform.node()} ({os.cpu_count()} CPUs)")
    print(format_table(r))
    print(f"exit codes server/emulator: {codes}; crash: {r['crash']}; "
          f"load: {load}; files in {workdir}")
    if not ns.no_docs:
        cmd = "python bench/realtime_hover.py" + (f" --seconds {ns.seconds:g}"
                                                  if ns.seconds != 60.0 else "") + \
            (f" --sched-fifo {ns.sched_fifo}" if ns.sched_fifo else "")
        update_docs(r, cmd)
    if ns.json:
        print(json.dumps(r))
    return 0 if codes == (0, 0) else 1


if __name__ == "__main__":
    sys.exit(main())
