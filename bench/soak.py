"""Soak: repeated saccades against the emulator, real processes on loopback, for minutes.

    .venv/bin/python bench/soak.py                 # 10 minutes (default)
    .venv/bin/python bench/soak.py --minutes 2 --json
    .venv/bin/python bench/soak.py --no-docs       # do not rewrite docs/benchmarks.md
    .venv/bin/python bench/soak.py --controller baseline

One flight server and one plant emulator (nominal scenario) run for the whole soak; the
operator loop arms, flies `saccade` (controller nn when policies/saccade.npz exists, else
baseline; --controller chooses), waits for LANDED, disarms and starts again; a flight that
does not land (killed, tipped over) is counted and the emulator restarted with a fresh
robot at the start point. Measured: tick lateness (every tick
of the flight log), DAC cycles applied / late / missed (the emulator's counters), the RSS of
both processes (sampled every few seconds; "flat" = the growth over the second half of the
soak), the flight log's completeness (every tick run is in the log: rows + skipped ticks =
span) and the flights' outcomes. Prints a table (or --json), and writes the "Soak" section
of docs/benchmarks.md with the command, the figures and the host's load average.

The `Session` class here (one server kept across emulator runs, emulators started and
stopped per case, both control sockets, a bounded control-port load generator) is also the
harness of tests/test_faults_realtime.py and tests/test_security.py.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from flight_server.client import NoReply, call  # noqa: E402
from flight_server.shell import ControlConfig  # noqa: E402
from hil import (  # noqa: E402  # noqa: E402
    DEFAULT_RT_PRIORITY,
    FlightError,
    base_mode,
    dumps_toml,
    free_udp_ports,
    write_run_config,
)
from hil.live import _Procs, _realtime  # noqa: E402
from protocol import encode_request, make_request  # noqa: E402
from realtime import percentile_summary  # noqa: E402

DOCS = REPO / "docs" / "benchmarks.md"
END_MODES = frozenset({"LANDED", "KILLED", "IDLE"})


# --------------------------------------------------------------------------- harness


@dataclass
class EmulatorRun:
    """One plant-emulator process: its files and its Popen."""

    tag: str
    scenario: str
    truth: Path
    summary: Path
    out: Path
    proc: subprocess.Popen[bytes]
    started: float

    def read_summary(self) -> dict[str, Any] | None:
        try:
            return json.loads(self.summary.read_text())
        except (OSError, json.JSONDecodeError):
            return None


@dataclass
class Flight:
    """One flight flown by `Session.fly`: operator times (host monotonic s) and the modes
    seen by polling (the flight log has them all)."""

    name: str
    controller: str
    t_fly: float
    t_end: float
    final_mode: str
    polled_modes: list[str] = field(default_factory=list)


def set_keys(config: Path, values: dict[tuple[str, str], Any]) -> None:
    """Rewrite TOML keys of a generated config: {("server.phaselock", "lost_timeout_ms"): 200}."""
    with config.open("rb") as fh:
        doc = tomllib.load(fh)
    for (table, key), v in values.items():
        d = doc
        for part in table.split("."):
            d = d.setdefault(part, {})
        d[key] = v
    config.write_text(dumps_toml(doc, f"generated config with overrides {sorted(values)}"))


class Session:
    """A flight server kept running while emulators come and go (all on 127.0.0.1).

    workdir: run folder. overrides: config keys to change (set_keys). rt_priority: SCHED_FIFO
    of the server (the emulator gets one less), each pinned to its own core when there are
    two (refused quietly without the permission).
    """

    def __init__(self, workdir: Path, *, overrides: dict[tuple[str, str], Any] | None = None,
                 rt_priority: int = DEFAULT_RT_PRIORITY) -> None:
        self.dir = workdir.resolve()
        self.dir.mkdir(parents=True, exist_ok=True)
        self.two = (os.cpu_count() or 1) >= 2 and rt_priority > 0
        self.rt = rt_priority
        self.files = write_run_config(self.dir, rt_priority=rt_priority,
                                      server_cpus=[1] if self.two else None)
        if overrides:
            set_keys(self.files.config, overrides)
        self.ctl_cfg = ControlConfig.load(self.files.config)
        self.address = ("127.0.0.1", self.ctl_cfg.address[1])
        self.emu_control = ("127.0.0.1", free_udp_ports(1)[0])
        self.procs = _Procs()
        self.server: subprocess.Popen[bytes] | None = None
        self.emulator: EmulatorRun | None = None
        self.emulators: list[EmulatorRun] = []
        self.flight_log = self.files.flight_log
        self.server_out = self.files.server_out
        self.server_started = 0.0
        self.logs: list[Path] = []

    # -- processes ---------------------------------------------------------------------------
    def start_server(self, log: Path | None = None) -> None:
        if log is not None:
            self.flight_log = log
        self.flight_log.unlink(missing_ok=True)
        self.server_started = time.monotonic()
        self.server = self.procs.start(
            f"flight-server-{len(self.procs.procs)}",
            [sys.executable, "-m", "flight_server.shell.cli", "--config", str(self.files.config),
             "--log", str(self.flight_log)], self.server_out)

    def start_emulator(self, scenario: str = "nominal", *, seed: int = 1,
                       start_state: Path | None = None,
                       start_position: tuple[float, float, float] | None = (0.0, 0.0, 0.0)
                       ) -> EmulatorRun:
        """A new emulator process (the previous one must be stopped)."""
        n = len(self.emulators)
        tag = f"emu{n}"
        truth = self.dir / f"truth_{tag}.mcap"
        summary = self.dir / f"summary_{tag}.json"
        out = self.dir / f"{tag}.log"
        for f in (truth, summary):
            f.unlink(missing_ok=True)
        argv = [sys.executable, "-m", "plant_emulator.cli", "--config", str(self.files.config),
                "--scenario", scenario, "--summary", str(summary), "--truth", str(truth),
                "--seed", str(seed), "--control", f"{self.emu_control[0]}:{self.emu_control[1]}"]
        if start_state is not None:
            argv += ["--start-state", str(start_state)]
        if start_position is not None and start_state is None:
            argv += ["--start-position", *(str(v) for v in start_position)]
        proc = self.procs.start(f"plant-emulator-{tag}", argv, out)
        if self.rt > 0:
            _realtime(proc.pid, self.rt - 1 if self.rt > 1 else 1, {0} if self.two else None)
        run = EmulatorRun(tag, scenario, truth, summary, out, proc, time.monotonic())
        self.emulator = run
        self.emulators.append(run)
        return run

    def stop_emulator(self, sig: int = signal.SIGINT, timeout: float = 20.0
                      ) -> dict[str, Any] | None:
        """Stop the current emulator (SIGINT: it writes its summary); its summary or None."""
        run = self.emulator
        if run is None:
            return None
        if run.proc.poll() is None:
            run.proc.send_signal(sig)
        self.procs.stop(f"plant-emulator-{run.tag}", timeout)
        self.emulator = None
        return run.read_summary()

    def new_server_log(self) -> None:
        """Stop the server (on the ground) and start a new one with its own flight log
        (flight_N.mcap; the output goes on in the same file)."""
        if self.server is not None and self.server.poll() is None:
            self.stop_server()
        self.logs.append(self.flight_log)
        self.start_server(self.dir / f"flight_{len(self.logs)}.mcap")

    def restart_emulator(self, scenario: str = "nominal", *, seed: int = 1,
                         ready_timeout: float = 30.0, max_log_s: float | None = None,
                         **kw: Any) -> EmulatorRun:
        """Stop the current emulator (if any), wait until the server has seen the DAC go
        (phase lock lost) and start a new one; returns once the server has relocked to it
        with a healthy estimate. max_log_s: when the server's log is older than this, the
        server is restarted too (a new log file, so reading it back stays quick)."""
        fresh = False
        if max_log_s is not None and time.monotonic() - self.server_started > max_log_s:
            self.stop_emulator()
            self.emulator = None
            self.new_server_log()
            fresh = True
        if self.emulator is not None:
            self.stop_emulator()
        if self.emulators and not fresh:  # the last one is gone: the server must see it
            end = time.monotonic() + 5.0
            while not (self.status().get("dac") or {}).get("lost"):
                if time.monotonic() > end:
                    raise FlightError("the server did not notice the emulator stop")
                time.sleep(0.05)
        run = self.start_emulator(scenario, seed=seed, **kw)
        self.wait_ready(ready_timeout)
        return run

    def kill_server(self) -> float:
        """SIGKILL the server; returns the host time of the kill."""
        assert self.server is not None
        t = time.monotonic()
        self.server.kill()
        self.server.wait(10.0)
        return t

    def stop_server(self, timeout: float = 30.0) -> int | None:
        if self.server is None:
            return None
        for name, proc, *_ in self.procs.procs:
            if proc is self.server:
                return self.procs.stop(name, timeout)
        return None

    def close(self) -> None:
        self.procs.stop_all()

    def check_alive(self) -> None:
        if self.server is not None and self.server.poll() is not None:
            raise FlightError(f"flight-server exited with {self.server.returncode}:\n"
                              + tail(self.server_out))
        if self.emulator is not None and self.emulator.proc.poll() is not None:
            raise FlightError(f"plant-emulator exited with {self.emulator.proc.returncode}:\n"
                              + tail(self.emulator.out))

    # -- control -----------------------------------------------------------------------------
    def request(self, cmd: str, args: dict[str, Any] | None = None, *, timeout: float = 0.5,
                retries: int = 4) -> tuple[bool, Any]:
        for _ in range(20):  # "busy" (queue full under a flood) asks for a retry
            rep = call(self.address, self.ctl_cfg.secret, cmd, args or {}, timeout=timeout,
                       retries=retries)
            if rep.ok or not str(rep.error).startswith("busy"):
                break
            time.sleep(0.02)
        return rep.ok, (rep.result or {}) if rep.ok else rep.error

    def ctl(self, cmd: str, args: dict[str, Any] | None = None) -> dict[str, Any]:
        ok, res = self.request(cmd, args)
        if not ok:
            raise FlightError(f"{cmd} refused: {res}")
        return res

    def status(self) -> dict[str, Any]:
        return self.ctl("status")

    def mode(self) -> str:
        return base_mode(str(self.status().get("mode", "?")))

    def emu(self, req: dict[str, Any], timeout: float = 1.0) -> dict[str, Any]:
        """One fault-control request to the emulator ({"inject": {...}}, {"fire": NAME} ...)."""
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.settimeout(timeout)
            s.sendto(json.dumps(req).encode(), self.emu_control)
            rep = json.loads(s.recvfrom(65536)[0])
        if not rep.get("ok"):
            raise FlightError(f"emulator refused {req}: {rep.get('error')}")
        return rep

    def wait_ready(self, timeout: float = 30.0) -> dict[str, Any]:
        """Until the estimate is healthy and the DAC phase locked; the status."""
        end = time.monotonic() + timeout
        st: dict[str, Any] = {}
        while time.monotonic() < end:
            self.check_alive()
            try:
                st = self.ctl("status")
            except NoReply:
                time.sleep(0.2)
                continue
            if (st.get("estimate") or {}).get("healthy") and (st.get("dac") or {}).get("locked") \
                    and not (st.get("dac") or {}).get("lost"):
                return st
            time.sleep(0.1)
        raise FlightError(f"not ready within {timeout:.0f} s: mode {st.get('mode')}, estimate "
                          f"{st.get('estimate')}, dac {st.get('dac')}")

    def wait_mode(self, modes: set[str] | frozenset[str], timeout: float,
                  poll: float = 0.05, seen: list[str] | None = None) -> str:
        end = time.monotonic() + timeout
        while True:
            self.check_alive()
            m = self.mode()
            if seen is not None and (not seen or seen[-1] != m):
                seen.append(m)
            if m in modes:
                return m
            if time.monotonic() > end:
                raise FlightError(f"mode {m} after {timeout:.1f} s, waiting for {sorted(modes)}")
            time.sleep(poll)

    def to_armed(self) -> None:
        """Whatever the mode on the ground (KILLED, LANDED, IDLE): back to ARMED."""
        m = self.mode()
        if m == "KILLED":
            self.ctl("reset")
            m = self.mode()
        if m == "LANDED":
            self.ctl("disarm")
            m = self.mode()
        if m != "ARMED":
            self.ctl("arm")

    def fly(self, name: str = "saccade", controller: str = "baseline", duration: float = 4.9,
            settle: float = 8.0, at_start: Any = None) -> Flight:
        """Arm (from any ground mode), fly NAME and wait for LANDED, KILLED or IDLE.
        at_start(t_fly) runs right after the fly request was accepted."""
        self.to_armed()
        time.sleep(0.2)
        self.ctl("fly", {"name": name, "controller": controller})
        t_fly = time.monotonic()
        seen: list[str] = ["TRACKING"]
        if at_start is not None:
            at_start(t_fly)
        final = self.wait_mode(END_MODES, timeout=duration + settle, seen=seen)
        return Flight(name, controller, t_fly, time.monotonic(), final, seen)


def tail(path: Path, n: int = 15) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return ""


# --------------------------------------------------------------------------- load generator


def flood_worker(address: tuple[str, int], secret: bytes, rate: float, seconds: float,
                 sources: int, seed: int) -> dict[str, Any]:
    """Send `rate` datagrams/s for `seconds` from `sources` sockets: a third valid signed
    requests (fresh nonces), a third invalid (bad MAC, stale, replayed), a third garbage
    bytes. Paced on the monotonic clock in 1 ms batches; bounded by rate x seconds."""
    if not address[0].startswith("127."):
        raise ValueError("the load generator sends to loopback only")
    rng = np.random.default_rng(seed)
    socks = []
    for _ in range(sources):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setblocking(False)
        s.bind(("127.0.0.1", 0))
        socks.append(s)
    replay = encode_request(make_request(secret, "status"))
    counts = {"valid": 0, "invalid": 0, "garbage": 0}
    sent = errors = replies = 0
    t0 = time.monotonic()
    batch = max(1, round(rate * 1e-3))
    n_total = int(rate * seconds)
    i = 0
    while i < n_total:
        kind = i % 6
        if kind in (0, 1):
            data = encode_request(make_request(secret, "status"))
            counts["valid"] += 1
        elif kind in (2, 3):
            if kind == 2:
                data = encode_request(make_request(b"not-the-secret-0123456789", "kill"))
            elif i % 12 == 3:
                data = replay
            else:
                data = encode_request(make_request(secret, "arm", ts=time.time() - 60.0))
            counts["invalid"] += 1
        else:
            data = rng.bytes(int(rng.integers(0, 600)))
            counts["garbage"] += 1
        try:
            socks[i % sources].sendto(data, address)
            sent += 1
        except OSError:
            errors += 1
        i += 1
        if i % batch == 0:
            for s in socks:  # drain replies so the socket buffers never fill
                try:
                    while True:
                        s.recv(65536)
                        replies += 1
                except OSError:
                    pass
            due = t0 + i / rate
            while (d := due - time.monotonic()) > 0:
                time.sleep(d)
    for s in socks:
        s.close()
    return {"sent": sent, "send_errors": errors, "replies": replies, **counts,
            "seconds": round(time.monotonic() - t0, 3)}


class Flood:
    """A bounded control-port load generator in its own process (127.0.0.1 only). The
    secret reaches it through the environment, never the command line."""

    ENV = "SOAK_FLOOD_SECRET"

    def __init__(self, address: tuple[str, int], secret: bytes, rate: float = 10000.0,
                 seconds: float = 6.0, sources: int = 4, seed: int = 0) -> None:
        if not address[0].startswith("127."):
            raise ValueError("the load generator sends to loopback only")
        self.argv = [sys.executable, str(Path(__file__).resolve()), "--flood-worker",
                     f"{address[0]}:{address[1]}", "--rate", str(rate), "--seconds",
                     str(seconds), "--sources", str(sources), "--seed", str(seed)]
        self.env = dict(os.environ, **{self.ENV: secret.hex()})
        self.seconds = seconds
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self) -> None:
        self.proc = subprocess.Popen(self.argv, env=self.env, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, cwd=REPO)

    def join(self) -> dict[str, Any]:
        assert self.proc is not None
        try:
            out, err = self.proc.communicate(timeout=self.seconds + 30.0)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.communicate()
            return {"sent": None, "error": "load generator did not finish"}
        try:
            return dict(json.loads(out.decode().strip().splitlines()[-1]))
        except (ValueError, IndexError):
            return {"sent": None, "error": err.decode()[-500:]}


# --------------------------------------------------------------------------- log checks


def tick_continuity(t: np.ndarray, late_us: np.ndarray | None = None,
                    period: float = 1e-3) -> dict[str, Any]:
    """Continuity of the ticks of a flight log. t: tick times (s); late_us: each tick's
    lateness (us), so t - late is its deadline, which lies on the scheduler's grid
    t0 + n period: then `missing` is exactly the number of grid ticks absent from the rows
    (the scheduler's skipped ticks, if the log lost nothing). Without late_us the gaps
    between the times are rounded. Also: rows, span (ticks), largest gap (s), and
    non-increasing steps."""
    if t.size < 2:
        return {"rows": int(t.size), "span": int(t.size), "missing": 0, "max_gap": 0.0,
                "backwards": 0}
    d = np.diff(t)
    if late_us is not None:
        dl = t - 1e-6 * np.nan_to_num(np.asarray(late_us, dtype=float))
        n = np.round((dl - dl[0]) / period).astype(np.int64)
        steps = np.diff(n)
        missing = int(np.sum(np.maximum(steps - 1, 0)))
        span = int(n[-1]) + 1
    else:
        missing = int(np.sum(np.maximum(np.round(d / period) - 1, 0)))
        span = round((t[-1] - t[0]) / period) + 1
    return {"rows": int(t.size), "span": span, "missing": missing, "max_gap": float(d.max()),
            "backwards": int(np.sum(d <= 0))}


def rss_kb(pid: int) -> int | None:
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    m = re.search(r"VmRSS:\s+(\d+) kB", text)
    return int(m.group(1)) if m else None


# --------------------------------------------------------------------------- soak


def _slope_kb_per_min(t: list[float], v: list[int]) -> float | None:
    if len(t) < 3:
        return None
    a = np.polyfit(np.asarray(t) / 60.0, np.asarray(v, dtype=float), 1)
    return float(a[0])


def soak(minutes: float, workdir: Path, say: Any = print, controller: str = "auto"
         ) -> dict[str, Any]:
    from plant_emulator import read_truth
    from protocol import read_flight_log

    if controller == "auto":
        controller = "nn" if (REPO / "policies" / "saccade.npz").exists() else "baseline"
    sess = Session(workdir)
    flights: list[dict[str, Any]] = []
    summaries: list[dict[str, Any] | None] = []
    rss: dict[str, list[int]] = {"server": [], "emulator": []}
    rss_t: list[float] = []
    load: list[float] = []
    t0 = time.monotonic()
    error = None
    try:
        sess.start_emulator("nominal")
        sess.start_server()
        sess.wait_ready(60.0)
        end = t0 + 60.0 * minutes
        next_sample = 0.0
        while time.monotonic() < end:
            try:
                fl = sess.fly("saccade", controller)
            except (FlightError, NoReply) as exc:  # e.g. the host froze a process
                if sess.server is not None and sess.server.poll() is not None:
                    raise
                emu_gone = sess.emulator is not None and sess.emulator.proc.poll() is not None
                say(f"flight {len(flights) + 1} failed: {exc}"
                    + (" (the emulator process ended: restarted)" if emu_gone else ""))
                flights.append({"t_fly": time.monotonic(), "final": "ERROR",
                                "error": str(exc)[:300], "emulator_ended": emu_gone})
                time.sleep(1.0)
                try:
                    if sess.mode() not in END_MODES:
                        sess.ctl("kill")
                except (FlightError, NoReply):
                    pass
                summaries.append(sess.stop_emulator())
                sess.restart_emulator("nominal")
                continue
            flights.append({"t_fly": fl.t_fly, "final": fl.final_mode,
                            "modes": fl.polled_modes})
            now = time.monotonic()
            if now >= next_sample:
                next_sample = now + 5.0
                assert sess.server is not None and sess.emulator is not None
                a, b = rss_kb(sess.server.pid), rss_kb(sess.emulator.proc.pid)
                if a is not None and b is not None:
                    rss["server"].append(a)
                    rss["emulator"].append(b)
                    rss_t.append(now - t0)
                    load.append(os.getloadavg()[0])
            say(f"{(now - t0) / 60:5.1f} min  flight {len(flights):3d}: {fl.final_mode}  "
                f"rss server {rss['server'][-1] if rss['server'] else '-'} kB, emulator "
                f"{rss['emulator'][-1] if rss['emulator'] else '-'} kB, load "
                f"{os.getloadavg()[0]:.1f}")
            if fl.final_mode != "LANDED":
                # a fresh robot at the start point (a killed flight may leave it tipped over)
                summaries.append(sess.stop_emulator())
                sess.restart_emulator("nominal")
        st_final = sess.status()
        summaries.append(sess.stop_emulator())
        code = sess.stop_server()
    except Exception as exc:  # report what was measured
        error = f"{type(exc).__name__}: {exc}"
        st_final, code = {}, None
        say(f"soak stopped: {error}")
    finally:
        sess.close()
    wall = time.monotonic() - t0
    log = read_flight_log(sess.flight_log)
    t = log.ticks["t"]
    late = log.ticks["tick_late_us"]
    modes = log.ticks["mode"]
    flying = np.array([base_mode(m) not in ("IDLE", "ARMED", "LANDED", "KILLED")
                       for m in modes])
    cont = tick_continuity(t, late)
    last_status = log.status[-1] if log.status else {}
    skipped = int((last_status.get("tick") or {}).get("skipped", 0))
    half = len(rss_t) // 2
    done = [x for x in summaries if x]
    truth_rows = None
    try:
        truth_rows = int(read_truth(sess.emulators[0].truth)["t"].size)
    except Exception:
        pass
    out: dict[str, Any] = {
        "minutes": round(wall / 60.0, 2),
        "controller": controller,
        "flights": len(flights),
        "landed": sum(f["final"] == "LANDED" for f in flights),
        "outcomes": {m: sum(f["final"] == m for f in flights)
                     for m in sorted({f["final"] for f in flights})},
        "ticks": int(t.size),
        "tick_late_us": {
            **percentile_summary(late),
            "over_1ms": int(np.sum(late > 1000.0)),
            "over_1ms_flying": int(np.sum(late[flying] > 1000.0)),
            "max_flying": float(late[flying].max()) if flying.any() else None,
        },
        "log": {"complete": log.complete, "rows": cont["rows"], "span": cont["span"],
                "missing": cont["missing"], "skipped_by_scheduler": skipped,
                "status_tick_count": (last_status.get("tick") or {}).get("count"),
                "truth_samples": truth_rows},
        "dac": {k: sum(int((x.get("dac") or {}).get(k, 0)) for x in done)
                for k in ("cycles", "applied", "late", "missed")} if done else None,
        "watchdog_trips": sum(int(x["watchdog"]["trips"]) for x in done) if done else None,
        "emulator_runs": len(done),
        "emulator_crashes": [x["crash"]["reason"] for x in done if x.get("crash")],
        "server_exit": code,
        "rss_kb": {k: {"first": v[0] if v else None, "last": v[-1] if v else None,
                       "max": max(v) if v else None,
                       "slope_second_half_kb_per_min": _slope_kb_per_min(rss_t[half:],
                                                                         v[half:])}
                   for k, v in rss.items()},
        "load_average": {"min": round(min(load), 2) if load else None,
                         "mean": round(float(np.mean(load)), 2) if load else None,
                         "max": round(max(load), 2) if load else None},
        "server_dac_status": st_final.get("dac"),
        "error": error,
        "date": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
    }
    return out


def format_table(r: dict[str, Any]) -> str:
    tl = r["tick_late_us"]
    lg = r["log"]
    dac = r["dac"] or {}
    rows = [
        ("duration", f"{r['minutes']} min, controller {r['controller']}"),
        ("flights (landed)", f"{r['flights']} ({r['landed']}); outcomes {r['outcomes']}"),
        ("ticks logged", f"{r['ticks']}"),
        ("tick lateness p50 / p99 / p99.9 / max",
         f"{tl['p50']:.1f} / {tl['p99']:.1f} / {tl['p999']:.1f} / {tl['max']:.0f} us"),
        ("ticks later than 1 ms (all / in flight)",
         f"{tl['over_1ms']} / {tl['over_1ms_flying']}"),
        ("DAC cycles applied / late / missed",
         f"{dac.get('applied')} / {dac.get('late')} / {dac.get('missed')}"),
        ("DAC watchdog trips", f"{r['watchdog_trips']}"),
        ("log: complete, rows + skipped = span",
         f"{lg['complete']}, {lg['rows']} + {lg['skipped_by_scheduler']} vs {lg['span']} "
         f"(missing by gaps {lg['missing']})"),
    ]
    for k, v in r["rss_kb"].items():
        slope = v["slope_second_half_kb_per_min"]
        rows.append((f"RSS {k} first / last / max",
                     f"{v['first']} / {v['last']} / {v['max']} kB, second half "
                     f"{'-' if slope is None else f'{slope:+.1f}'} kB/min"))
    la = r["load_average"]
    rows.append(("load average (1 min) min / mean / max",
                 f"{la['min']} / {la['mean']} / {la['max']} (2 cores)"))
    if r.get("error"):
        rows.append(("error", r["error"]))
    w = max(len(a) for a, _ in rows)
    return "\n".join(f"{a.ljust(w)}  {b}" for a, b in rows)


def update_docs(r: dict[str, Any], command: str, path: Path = DOCS) -> None:
    """Replace (or append) the "## Soak" section of docs/benchmarks.md."""
    text = path.read_text() if path.exists() else "# Benchmarks\n"
    body = ["## Soak", "",
            f"`{command}` ({r['date']}): one flight server and one plant emulator (nominal "
            f"scenario) as real processes on loopback, the saccade flown again and again "
            f"(arm, fly, LANDED, disarm) with controller {r['controller']}, SCHED_FIFO and "
            f"one core each. The machine is a shared 2-core VM; the load average over the "
            f"run is in the table, and above 2 the two processes compete with other work.",
            "", "| figure | value |", "|---|---|"]
    for line in format_table(r).splitlines():
        k, _, v = line.partition("  ")
        body.append(f"| {k.strip()} | {v.strip()} |")
    body += ["", "Lateness is the start of each tick after its deadline, from every row of "
             "the flight log; DAC counters are the emulator's (a cycle with no new command "
             "while active is missed); RSS is sampled every 5 s between flights, and the "
             "slope over the second half of the soak says whether memory is flat.", ""]
    section = "\n".join(body)
    pat = re.compile(r"^## Soak\n.*?(?=^## |\Z)", re.S | re.M)
    if pat.search(text):
        text = pat.sub(section + "\n", text)
    else:
        text = text.rstrip("\n") + "\n\n" + section
    path.write_text(text.rstrip("\n") + "\n")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--no-docs", action="store_true", help="leave docs/benchmarks.md alone")
    ap.add_argument("--dir", type=Path, default=REPO / "runs" / "soak")
    ap.add_argument("--controller", default="auto", choices=("auto", "nn", "baseline"),
                    help="auto: nn when policies/saccade.npz exists, else baseline")
    ap.add_argument("--flood-worker", metavar="HOST:PORT", help=argparse.SUPPRESS)
    ap.add_argument("--rate", type=float, default=10000.0, help=argparse.SUPPRESS)
    ap.add_argument("--seconds", type=float, default=5.0, help=argparse.SUPPRESS)
    ap.add_argument("--sources", type=int, default=4, help=argparse.SUPPRESS)
    ap.add_argument("--seed", type=int, default=0, help=argparse.SUPPRESS)
    ns = ap.parse_args(argv)
    if ns.flood_worker:
        host, _, port = ns.flood_worker.rpartition(":")
        r = flood_worker((host, int(port)), bytes.fromhex(os.environ[Flood.ENV]), ns.rate,
                         ns.seconds, ns.sources, ns.seed)
        print(json.dumps(r))
        return 0
    def say(s):
        return (print(s, file=sys.stderr, flush=True))
    r = soak(ns.minutes, ns.dir, say, ns.controller)
    cmd = ".venv/bin/python bench/soak.py" + ("" if ns.minutes == 10.0
                                              else f" --minutes {ns.minutes:g}") + (
        "" if ns.controller == "auto" else f" --controller {ns.controller}")
    print(json.dumps(r, default=str) if ns.json else format_table(r))
    if not ns.no_docs:
        update_docs(r, cmd)
    tl = r["tick_late_us"]
    ok = (r["error"] is None and r["landed"] == r["flights"] and tl["over_1ms_flying"] == 0
          and (r["dac"] or {}).get("missed", 1) == 0)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["EmulatorRun", "Flight", "Flood", "Session", "rss_kb", "set_keys", "tick_continuity"]
