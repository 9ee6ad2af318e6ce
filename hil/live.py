"""One HIL flight: start plant-emulator and flight-server, fly through the control port, stop.

Sequence: both processes on a generated config (free loopback ports, logs in the run
folder); wait for a healthy estimate and a locked DAC phase; `arm`; `fly NAME
controller=...`; poll `status` until LANDED, KILLED, IDLE or a timeout (then `land`, and
`kill` if that does not end it); `disarm`; SIGINT the emulator (it writes its summary and
closes the truth log) and then the server (idle, it stops at once and closes its log). The
emulator stops first so the DAC side counts no missed cycles while the server shuts down.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from flight_server.client import NoReply, call
from flight_server.shell import ControlConfig
from hil.collect import base_mode
from hil.runconfig import BASE_CONFIG, RunFiles, write_run_config
from protocol import REPO

Progress = Callable[[str], None]
END_MODES = frozenset({"LANDED", "KILLED", "IDLE"})
DEFAULT_RT_PRIORITY = 30
"""SCHED_FIFO priority of the server (the emulator gets one less): real-time scheduling keeps
both processes on time on a shared 2-core host (measurements.md: max tick lateness 10 ms ->
0.9 ms with the other core busy); the tick's timerfd sleep + short spin leaves the CPU to
others between ticks, so the RT throttle never engages."""
OVERLOAD_WARN_SHARE = 0.01
"""Share of the ticks over one READY_SETTLE_S before arming that overran their period, above
which the run warns of an overloaded host. (The status's lateness percentiles cover the
server's first ticks too, which start-up makes late on any host: judged by them, flights on a
quiet host were announced as overloaded.)"""
READY_SETTLE_S = 1.0
"""s between the first healthy status and arming, over which the tick health is judged."""


class FlightError(RuntimeError):
    """The flight could not be flown (a process died, a request was refused, no estimate)."""


@dataclass(frozen=True)
class FlightSpec:
    """What to fly. rate_hz: feedback rate (None: the controller config's). policy: artifact
    to fly with controller "nn" (None: the shipped policies/NAME.npz). seed: emulator seed.
    rig_seed: member of the scenario's rig family (None: the rig as written).
    settle_s: time allowed after the trajectory's end for the touchdown (s). rt_priority:
    SCHED_FIFO priority of both processes, each pinned to its own core when there are two
    (as on a lab PC; 0: ordinary scheduling; refused quietly without the permission).
    dac_target: the emulator's --dac-target ("auto" or HOST:PORT, docs/embedded.md; None:
    its own DAC model). c_policy, c_policy_variant: the server's --c-policy and
    --c-policy-variant (the exported C policy in place of the NumPy runtime; None: the
    config's). base_config: the config the run's is written from (None: configs/
    emulator.toml; e.g. one with a [dac_link] key). core: (key, value) pairs set in its
    [core]. actuators: the server's actuator calibration (None: the config's)."""

    trajectory: str
    scenario: str = "nominal"
    controller: str = "baseline"
    rate_hz: int | None = None
    policy: Path | None = None
    seed: int = 1
    rig_seed: int | None = None
    settle_s: float = 8.0
    startup_timeout_s: float = 20.0
    dac_target: str | None = None
    rt_priority: int = DEFAULT_RT_PRIORITY
    c_policy: Path | None = None
    c_policy_variant: str | None = None
    base_config: Path | None = None
    core: tuple[tuple[str, Any], ...] = ()
    actuators: Path | None = None


def _rig_args(rig_seed: int | None) -> list[str]:
    return [] if rig_seed is None else ["--rig-seed", str(rig_seed)]


def _c_policy_args(spec: FlightSpec) -> list[str]:
    """The server's --c-policy / --c-policy-variant of spec (an absolute path)."""
    args = [] if spec.c_policy is None else ["--c-policy", str(Path(spec.c_policy).resolve())]
    if spec.c_policy_variant is not None:
        args += ["--c-policy-variant", spec.c_policy_variant]
    return args


@dataclass(frozen=True)
class FlightOutcome:
    """files: the run folder's files. final_mode: the server's mode when the flight ended.
    error: why the flight was not flown to the end (None: it was). wall_s: duration.
    load_average: the host's 1-minute load average at the end (2 cores: above ~2 the two
    processes compete with other work)."""

    files: RunFiles
    final_mode: str
    error: str | None
    wall_s: float
    load_average: float | None = None


def _tail(path: Path, n: int = 12) -> str:
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError:
        return ""
    return "\n".join(lines[-n:])


class _Procs:
    """The two child processes, stopped in order (and killed if they hang)."""

    def __init__(self) -> None:
        self.procs: list[tuple[str, subprocess.Popen[bytes], IO[bytes], Path]] = []

    def start(self, name: str, argv: list[str], out: Path) -> subprocess.Popen[bytes]:
        fh = out.open("wb")
        env = dict(os.environ)
        env["PYTHONUNBUFFERED"] = "1"
        proc = subprocess.Popen(argv, stdout=fh, stderr=subprocess.STDOUT, cwd=REPO, env=env)
        self.procs.append((name, proc, fh, out))
        return proc

    def check_alive(self) -> None:
        for name, proc, _, out in self.procs:
            if proc.poll() is not None:
                raise FlightError(f"{name} exited with code {proc.returncode}:\n{_tail(out)}")

    def stop(self, name: str, timeout: float) -> int | None:
        for n, proc, fh, _ in self.procs:
            if n != name:
                continue
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(timeout)
                except subprocess.TimeoutExpired:
                    proc.terminate()
                    try:
                        proc.wait(5.0)
                    except subprocess.TimeoutExpired:
                        proc.kill()
                        proc.wait(5.0)
            fh.close()
            return proc.returncode
        return None

    def stop_all(self) -> None:
        for name, *_ in list(self.procs):
            self.stop(name, 10.0)


def _realtime(pid: int, priority: int, cpus: set[int] | None) -> bool:
    """SCHED_FIFO (and affinity) for a child process; False when not permitted."""
    try:
        if cpus:
            os.sched_setaffinity(pid, cpus)
        os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(priority))
        return True
    except (OSError, AttributeError):
        return False


def _request(ctl: ControlConfig, cmd: str, args: dict[str, Any] | None = None) -> Any:
    host, port = ctl.address
    if host in ("0.0.0.0", "::"):
        host = "127.0.0.1"
    rep = call((host, port), ctl.secret, cmd, args or {}, timeout=0.5, retries=4)
    if not rep.ok:
        raise FlightError(f"{cmd} refused: {rep.error}")
    return rep.result or {}


def _fmt_p(p: Any) -> str:
    try:
        return "(" + ", ".join(f"{100 * float(v):+6.1f}" for v in p) + ") cm"
    except (TypeError, ValueError):
        return "-"


def fly(spec: FlightSpec, run_dir: Path, duration_s: float,
        progress: Progress | None = None) -> FlightOutcome:
    """Fly spec once with the run's files in run_dir. duration_s: the trajectory's length.
    Never raises for a failed flight: the outcome's error says what went wrong (the logs are
    kept for inspection); raises FlightError only when the processes cannot be started."""
    say = progress or (lambda s: None)
    t_wall0 = time.monotonic()
    two = (os.cpu_count() or 1) >= 2 and spec.rt_priority > 0
    files = write_run_config(run_dir, base=spec.base_config or BASE_CONFIG,
                             rate_hz=spec.rate_hz, policy=spec.policy,
                             trajectory=spec.trajectory if spec.policy else None,
                             seed=spec.seed, rt_priority=spec.rt_priority,
                             server_cpus=[1] if two else None, core=dict(spec.core),
                             actuators=spec.actuators)
    for f in (files.flight_log, files.truth, files.summary):
        f.unlink(missing_ok=True)
    ctl = ControlConfig.load(files.config)
    procs = _Procs()
    py = sys.executable
    final_mode = "?"
    error: str | None = None
    try:
        emu = procs.start("plant-emulator", [py, "-m", "plant_emulator.cli", "--config",
                                             str(files.config), "--scenario", spec.scenario,
                                             "--summary", str(files.summary), "--truth",
                                             str(files.truth), "--seed", str(spec.seed),
                                             *_rig_args(spec.rig_seed),
                                             "--dac-target", spec.dac_target or "none"],
                          files.emulator_out)
        if spec.rt_priority > 0:
            _realtime(emu.pid, spec.rt_priority - 1 if spec.rt_priority > 1 else 1,
                      {0} if two else None)
        procs.start("flight-server", [py, "-m", "flight_server.shell.cli", "--config",
                                      str(files.config), "--log", str(files.flight_log),
                                      *_c_policy_args(spec)],
                    files.server_out)
        started: list[float] = []
        try:
            final_mode = _operate(spec, ctl, procs, duration_s, say, started)
        except (FlightError, NoReply) as exc:
            error = str(exc)
            say(f"flight failed: {error.splitlines()[0]}")
            try:
                final_mode = str(_request(ctl, "status").get("mode", "?"))
                if base_mode(final_mode) not in END_MODES:
                    _request(ctl, "kill")
            except (FlightError, NoReply):
                pass
        if started:
            # a flight that ended early (killed, crashed): keep the truth running to the end
            # of the trajectory, so its metrics cover the maneuver segment
            rest = started[0] + duration_s + 0.3 - time.monotonic()
            if rest > 0:
                time.sleep(rest)
        rc_emu = procs.stop("plant-emulator", 20.0)
        rc_srv = procs.stop("flight-server", 30.0)
        if error is None and (rc_emu != 0 or rc_srv != 0):
            error = f"exit codes: plant-emulator {rc_emu}, flight-server {rc_srv}"
    finally:
        procs.stop_all()
    return FlightOutcome(files, final_mode, error, time.monotonic() - t_wall0,
                         round(os.getloadavg()[0], 2))


def _operate(spec: FlightSpec, ctl: ControlConfig, procs: _Procs, duration_s: float,
             say: Progress, started: list[float]) -> str:
    """Arm, fly, wait for the end, disarm. Returns the mode the flight ended in."""
    deadline = time.monotonic() + spec.startup_timeout_s
    while True:
        procs.check_alive()
        try:
            st = _request(ctl, "status")
            est = st.get("estimate") or {}
            if est.get("healthy") and (st.get("dac") or {}).get("locked"):
                break
        except NoReply:
            st = {}
        if time.monotonic() > deadline:
            raise FlightError(f"no healthy estimate and DAC lock within "
                              f"{spec.startup_timeout_s:.0f} s (status: mode "
                              f"{st.get('mode')}, estimate {st.get('estimate')})")
        time.sleep(0.2)
    tick0 = st.get("tick") or {}
    time.sleep(READY_SETTLE_S)
    st = _request(ctl, "status")
    tick1 = st.get("tick") or {}
    ticks = int(tick1.get("count", 0)) - int(tick0.get("count", 0))
    over = int(tick1.get("overruns", 0)) - int(tick0.get("overruns", 0))
    say(f"server ready: estimate at {_fmt_p((st.get('estimate') or {}).get('p'))}, mocap "
        f"{(st.get('mocap') or {}).get('rate_hz')} Hz, {over} of {ticks} ticks overran in "
        f"the last {READY_SETTLE_S:.0f} s, load average {os.getloadavg()[0]:.1f}")
    if ticks > 0 and over > OVERLOAD_WARN_SHARE * ticks:
        say(f"warning: {over} of the server's last {ticks} ticks overran their period: the "
            f"machine is overloaded and this flight will not be real time")
    _request(ctl, "arm")
    time.sleep(0.3)
    args: dict[str, Any] = {"name": spec.trajectory, "controller": spec.controller}
    _request(ctl, "fly", args)
    say(f"fly {spec.trajectory} controller={spec.controller}"
        + (f" rate={spec.rate_hz} Hz" if spec.rate_hz else ""))
    t_fly = time.monotonic()
    started.append(t_fly)
    limit = t_fly + duration_s + spec.settle_s
    landing_forced = False
    last_mode = ""
    next_report = 0.0
    mode = ""
    while True:
        time.sleep(0.2)
        procs.check_alive()
        st = _request(ctl, "status")
        mode = str(st.get("mode", "?"))
        now = time.monotonic()
        if mode != last_mode or now >= next_report:
            p = (st.get("estimate") or {}).get("p")
            say(f"t = {now - t_fly:5.1f} s  {mode:<24s} p = {_fmt_p(p)}")
            last_mode = mode
            next_report = now + 1.0
        if base_mode(mode) in END_MODES:
            break
        if now > limit:
            if not landing_forced:
                say("timeout: land")
                landing_forced = True
                limit = now + 10.0
                try:
                    _request(ctl, "land")
                except FlightError:
                    _request(ctl, "kill")
            else:
                _request(ctl, "kill")
                raise FlightError(f"not landed {spec.settle_s + 10:.0f} s after the end of "
                                  f"the trajectory: killed (mode {mode})")
    if base_mode(mode) == "LANDED":
        _request(ctl, "disarm")
    elif base_mode(mode) == "KILLED":
        raise FlightError(f"the server killed the flight: {st.get('events')}")
    if landing_forced:
        raise FlightError("the trajectory did not end in a touchdown; landed on request")
    return mode


def read_summary(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
