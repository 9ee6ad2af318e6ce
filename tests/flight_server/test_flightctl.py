"""flightctl against a fake server on 127.0.0.1: formatting, --json, retries, exit codes."""

from __future__ import annotations

import json
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

from flight_server.client import flightctl
from flight_server.shell import ControlConfig, ControlPort
from tests.support.netconfig import write_service_config
from tests.support.service_run import flightctl_run, serve_while

SECRET = "flightctl-test-secret-0123"

STATUS = {
    "mode": "HOVER",
    "trajectory": None,
    "tick": {"count": 12000, "late_p50_us": 0.4, "late_p99_us": 6.2, "late_p999_us": 310.0,
             "late_max_us": 900.5, "overruns": 0},
    "compute_us": {"p50": 180.2, "p99": 350.0, "max": 800.0},
    "mocap": {"received": 4800, "accepted": 4790, "rejected": 10, "duplicates": 3,
              "out_of_order": 2, "gaps": 5, "rate_hz": 399.8},
    "dac": {"sent": 3960, "late": 0, "missed": 0, "phase_err_p99_us": 12.5},
    "latency_us": {"mocap_to_dac_p50": 700.0, "mocap_to_dac_p99": 1300.0},
    "estimate": {"p": [0.0, 0.001, 0.1], "v": [0.0, 0.0, 0.0], "q": [1.0, 0.0, 0.0, 0.0],
                 "omega": [0.0, 0.0, 0.0], "tau_ext": [1e-7, -2e-7]},
}


class FakeServer:
    """A ControlPort on a real UDP socket served by a thread; `drop_first` ignores N."""

    def __init__(self, drop_first: int = 0) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.address = self.sock.getsockname()
        self.drop_first = drop_first
        self.seen = 0
        self.mode = "IDLE"
        self.requests: list[tuple[str, dict]] = []
        cfg = ControlConfig(address=self.address, bind=self.address, secret=SECRET.encode())
        self.port = ControlPort(cfg, self.handle, self._send)
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _send(self, data: bytes, addr: Any) -> None:
        self.sock.sendto(data, addr)

    def handle(self, cmd: str, args: dict[str, Any], now: float) -> tuple[bool, Any]:
        self.requests.append((cmd, args))
        if cmd == "status":
            return True, dict(STATUS, mode=self.mode)
        if cmd == "list":
            return True, {"trajectories": [
                {"name": "hover", "duration_s": 10.0, "policy": True},
                {"name": "flip", "duration_s": 3.2, "policy": False}]}
        if cmd == "arm":
            if self.mode != "IDLE":
                return False, f"cannot arm: mode is {self.mode}"
            self.mode = "ARMED"
            return True, {"mode": "ARMED"}
        if cmd == "fly":
            return True, {"mode": "TRACKING", "trajectory": args["name"]}
        if cmd == "heartbeat":
            return True, {"mode": self.mode, "operator_timeout_s": 0.5}
        return False, f"cannot {cmd} in mode {self.mode}"

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(8192)
            except TimeoutError:
                continue
            except OSError:
                return
            self.seen += 1
            if self.seen <= self.drop_first:
                continue
            self.port.on_datagram(data, addr, time.monotonic())
            self.port.process(time.monotonic(), time.time(), max_n=10)

    def close(self) -> None:
        self._stop.set()
        self._t.join()
        self.sock.close()


def config_for(tmp_path: Path, address: tuple[str, int]) -> Path:
    p = tmp_path / "c.toml"
    p.write_text(f'[network]\ncontrol = "{address[0]}:{address[1]}"\n'
                 f'[control]\nsecret = "{SECRET}"\n')
    return p


@pytest.fixture
def server() -> Iterator[FakeServer]:
    s = FakeServer()
    yield s
    s.close()


run = flightctl_run


def test_status_table(tmp_path: Path, server: FakeServer) -> None:
    code, out, _ = run(config_for(tmp_path, server.address), "status")
    assert code == 0
    lines = out.splitlines()
    assert lines[0].split() == ["mode", "IDLE"]
    assert lines[1].split() == ["trajectory", "-"]
    # sections in the fixed order, each with aligned key/value rows
    titles = [ln for ln in lines if ln and not ln.startswith(" ") and len(ln.split()) == 1]
    assert titles == ["tick", "compute_us", "mocap", "dac", "latency_us", "estimate"]
    assert "  late_p99_us   6.2" in lines
    assert "  p        [0, 0.001, 0.1]" in lines
    assert "  tau_ext  [1.000e-07, -2.000e-07]" in lines


def test_status_json_fields(tmp_path: Path, server: FakeServer) -> None:
    code, out, _ = run(config_for(tmp_path, server.address), "--json", "status")
    assert code == 0
    obj = json.loads(out)
    for key in ("mode", "trajectory", "tick", "compute_us", "mocap", "dac", "latency_us",
                "estimate"):
        assert key in obj
    assert obj["tick"]["late_p999_us"] == 310.0


def test_list_table(tmp_path: Path, server: FakeServer) -> None:
    code, out, _ = run(config_for(tmp_path, server.address), "list")
    assert code == 0
    assert out.splitlines() == ["name   duration_s  policy",
                                "hover  10          yes",
                                "flip   3.2         no"]


def test_commands_and_error_exit_code(tmp_path: Path, server: FakeServer) -> None:
    cfg = config_for(tmp_path, server.address)
    code, out, _ = run(cfg, "arm")
    assert code == 0 and out.splitlines()[0] == "ok: arm"
    code, out, err = run(cfg, "arm")
    assert code == 1 and out == "" and err.strip() == "error: cannot arm: mode is ARMED"
    code, out, _ = run(cfg, "--json", "takeoff")
    assert code == 1 and json.loads(out) == {"ok": False,
                                             "error": "cannot takeoff in mode ARMED"}
    code, out, _ = run(cfg, "fly", "flip", "--rate", "500")
    assert code == 0 and "trajectory  flip" in out
    assert server.requests[-1] == ("fly", {"name": "flip", "rate_hz": 500.0})


def test_retry_with_fresh_nonce(tmp_path: Path) -> None:
    s = FakeServer(drop_first=1)
    try:
        code, out, _ = run(config_for(tmp_path, s.address), "--json", "status")
        assert code == 0 and json.loads(out)["mode"] == "IDLE"
        assert s.seen == 2
        assert s.port.stats.refused == {}  # the retry was fresh, not a replay
    finally:
        s.close()


def test_no_reply_exit_code(tmp_path: Path) -> None:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))  # bound but never answering
    try:
        code, _, err = run(config_for(tmp_path, sock.getsockname()), "--retries", "1",
                           "status")
    finally:
        sock.close()
    assert code == 3 and "no reply" in err and "2 attempt" in err


def test_wrong_secret_gets_no_believable_reply(tmp_path: Path, server: FakeServer) -> None:
    p = tmp_path / "bad.toml"
    p.write_text(f'[network]\ncontrol = "127.0.0.1:{server.address[1]}"\n'
                 '[control]\nsecret = "a-different-secret-987654"\n')
    code, _, err = run(p, "status")
    # the server's refusal is signed with its secret, which this config does not hold: it
    # cannot be told from a forgery and is not believed
    assert code == 3 and "wrong secret" in err


def test_config_error_exit_code(tmp_path: Path) -> None:
    p = tmp_path / "nokey.toml"
    p.write_text('[network]\ncontrol = "127.0.0.1:5"\n[control]\n')
    code, _, err = run(p, "status")
    assert code == 2 and "secret" in err


def test_watch_json_lines(tmp_path: Path, server: FakeServer) -> None:
    code, out, _ = run(config_for(tmp_path, server.address), "--json", "watch",
                       "--count", "3", "--interval", "0.01")
    assert code == 0
    assert [json.loads(x)["mode"] for x in out.splitlines()] == ["IDLE"] * 3


def test_heartbeats_once_and_every_interval(tmp_path: Path, server: FakeServer) -> None:
    cfg = config_for(tmp_path, server.address)
    code, out, _ = run(cfg, "heartbeat")
    assert code == 0 and out.startswith("ok: heartbeat") and "operator_timeout_s" in out
    code, out, _ = run(cfg, "heartbeat", "--every", "0.02", "--count", "4")
    assert code == 0 and out == ""          # quiet while the server answers ok
    code, _, _ = run(cfg, "--json", "watch", "--heartbeat", "--count", "2",
                     "--interval", "0.01")
    assert code == 0
    assert [c for c, _ in server.requests] == ["heartbeat"] * 5 + ["heartbeat", "status"] * 2


def test_fmt_value() -> None:
    assert flightctl.fmt_value(None) == "-"
    assert flightctl.fmt_value(True) == "yes"
    assert flightctl.fmt_value(1234.5678) == "1235"
    assert flightctl.fmt_value(2.5e-7) == "2.500e-07"
    assert flightctl.fmt_value([1, 2.5]) == "[1, 2.5]"
    assert flightctl.fmt_value({"a": 1}) == "a=1"


# --------------------------------------------------------------------------- the real shell


class ShellCore:
    """A minimal core for the service shell: modes, a landing that takes 50 ticks."""

    def __init__(self) -> None:
        self.mode = "IDLE"
        self.ticks = 0
        self.requests: list[str] = []
        self.mocap = 0
        self._landing_left = 0

    def on_mocap(self, data: bytes, t_arrival: float) -> None:
        self.mocap += 1

    def on_dac_sync(self, data: bytes, t_arrival: float) -> None:
        pass

    def tick(self, now: float) -> Any:
        self.ticks += 1
        if self.mode == "LANDING":
            self._landing_left -= 1
            if self._landing_left <= 0:
                self.mode = "LANDED"

        return SimpleNamespace(dac=None,
                               record={"mode": self.mode, "estimate": {"p": [0.0, 0.0, 0.1]}})

    def request(self, cmd: str, args: dict[str, Any], now: float) -> tuple[bool, Any]:
        self.requests.append(cmd)
        nxt = {("IDLE", "arm"): "ARMED", ("ARMED", "takeoff"): "HOVER",
               ("HOVER", "land"): "LANDING"}.get((self.mode, cmd))
        if nxt is None:
            return False, f"cannot {cmd} in mode {self.mode}"
        self.mode = nxt
        if nxt == "LANDING":
            self._landing_left = 50
        return True, {"mode": self.mode}

    def status(self, now: float) -> dict[str, Any]:
        return {"mode": self.mode, "trajectory": None, "mocap": {"received": self.mocap}}


def test_service_shell_status_commands_and_sigint_landing(tmp_path: Path) -> None:
    from flight_server.shell import FlightService, ServiceConfig
    from protocol import read_flight_log

    cfgp = tmp_path / "svc.toml"
    mocap, _, _, _ = write_service_config(cfgp, SECRET)
    core = ShellCore()
    svc = FlightService(ServiceConfig.load(cfgp), core, log_path=tmp_path / "f.mcap")
    results: dict[str, Any] = {}

    def operator() -> None:
        time.sleep(0.3)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as m:
            for _ in range(5):
                m.sendto(b"x", ("127.0.0.1", mocap))
        results["status"] = run(cfgp, "--json", "status")
        results["arm"] = run(cfgp, "arm")
        results["takeoff"] = run(cfgp, "takeoff")
        results["bad"] = run(cfgp, "takeoff")

    code = serve_while(svc, operator, 10.0)
    assert code == 0
    c, out, _ = results["status"]
    st = json.loads(out)
    assert c == 0 and st["mode"] == "IDLE" and st["mocap"]["received"] == 5
    assert set(st["tick"]) >= {"count", "late_p50_us", "late_p99_us", "late_p999_us",
                               "late_max_us", "overruns"}
    assert set(st["compute_us"]) == {"p50", "p99", "max"}
    assert results["arm"][0] == 0 and results["takeoff"][0] == 0
    assert results["bad"][0] == 1 and "HOVER" in results["bad"][2]
    # SIGINT while flying: land, wait for LANDED, stop
    assert core.requests[-1] == "land" and core.mode == "LANDED"
    log = read_flight_log(tmp_path / "f.mcap")
    assert log.complete and len(log) == core.ticks
    kinds = [e["kind"] for e in log.events]
    assert kinds[0] == "start" and "signal" in kinds and kinds[-1] == "stop"
    modes = [e["detail"]["mode"] for e in log.events if e["kind"] == "mode"]
    assert modes == ["IDLE", "ARMED", "HOVER", "LANDING", "LANDED"]
    assert log.status and log.status[-1]["mode"] == "LANDED"



def test_json_flag_is_accepted_before_and_after_the_command() -> None:
    from flight_server.client import build_parser

    p = build_parser()
    assert p.parse_args(["--config", "c.toml", "status", "--json"]).json is True
    assert p.parse_args(["--config", "c.toml", "--json", "status"]).json is True
    assert p.parse_args(["--config", "c.toml", "status"]).json is False
    ns = p.parse_args(["--config", "c.toml", "fly", "saccade", "--rate", "500", "--json"])
    assert ns.json is True and ns.rate == 500 and ns.name == "saccade"


class ScriptedServer:
    """Answers each request on 127.0.0.1 with the next of `script`: "forged" (an unsigned
    "ok"), "busy" (a signed busy reply) or "ok" (a signed ok)."""

    def __init__(self, script: list[str]) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.address = self.sock.getsockname()
        self.script = list(script)
        self.requests = 0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        from protocol import ControlReply, decode_request, encode_reply

        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(8192)
            except TimeoutError:
                continue
            except OSError:
                return
            self.requests += 1
            r = decode_request(data)
            what = self.script.pop(0) if self.script else "none"
            if what == "forged":
                self.sock.sendto(encode_reply(ControlReply(True, r.cmd, r.nonce, {})), addr)
            elif what == "busy":
                self.sock.sendto(encode_reply(ControlReply(
                    False, r.cmd, r.nonce, error="busy: request queue full, retry"),
                    SECRET.encode()), addr)
            elif what == "ok":
                self.sock.sendto(encode_reply(ControlReply(True, r.cmd, r.nonce, {}),
                                              SECRET.encode()), addr)

    def close(self) -> None:
        self._stop.set()
        self._t.join()
        self.sock.close()


def test_a_forged_ok_is_not_believed(tmp_path: Path) -> None:
    s = ScriptedServer(["forged", "forged", "forged"])
    try:
        code, _, err = run(config_for(tmp_path, s.address), "kill")
    finally:
        s.close()
    assert code == 3 and "3 reply(ies) not signed" in err and s.requests == 3


def test_busy_is_retried_with_a_fresh_request(tmp_path: Path) -> None:
    s = ScriptedServer(["busy", "busy", "forged", "ok"])
    forged = [0]
    try:
        rep = flightctl.call(s.address, SECRET.encode(), "land", timeout=0.3, retries=2,
                             forged=forged)
    finally:
        s.close()
    assert rep.ok and rep.cmd == "land"
    assert s.requests == 4 and forged == [1]


def test_busy_for_bounds_the_retries(tmp_path: Path) -> None:
    s = ScriptedServer(["busy"] * 100)
    try:
        code, _, err = run(config_for(tmp_path, s.address), "--busy-for", "0.3", "land")
    finally:
        s.close()
    assert code == 1 and "busy" in err
    assert 2 <= s.requests < 20      # backing off from 20 ms, not hammering
