"""A fake flight-server control port for client tests: it verifies every request's MAC with
protocol.control and answers with signed replies (tests/flight_server/test_api.py,
test_console.py)."""

from __future__ import annotations

import socket
import threading
from pathlib import Path
from typing import Any

from protocol import ControlReply, decode_request, encode_reply, verify_request

SECRET = "api-test-secret-0123456789"

TRAJECTORIES = [{"name": "saccade", "duration_s": 4.9, "policy": True},
                {"name": "flip", "duration_s": 3.2, "policy": False}]


class FakeControlServer:
    """A control server on 127.0.0.1 served by a thread.

    mode: the current mode; each accepted command moves it as the flight server would
    (fly -> TRACKING(NAME); `after` queues the modes later status replies step through).
    script: per request, "forged" (an ok signed with another secret), "busy", "silent",
    or nothing (served). requests: (cmd, args) of every request whose MAC verified.
    """

    def __init__(self, secret: str = SECRET, mode: str = "IDLE") -> None:
        self.secret = secret.encode()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.02)
        self.address: tuple[str, int] = self.sock.getsockname()
        self.mode = mode
        self.after: list[str] = []
        self.script: list[str] = []
        self.requests: list[tuple[str, dict[str, Any]]] = []
        self.unsigned = 0
        self.position = [0.0, 0.0, 0.0]
        self.operator_timeout = 0.0   # s, as [watchdogs] operator_timeout_ms (0: off)
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def commands(self) -> list[str]:
        with self.lock:
            return [c for c, _ in self.requests if c != "status"]

    def handle(self, cmd: str, args: dict[str, Any]) -> tuple[bool, dict[str, Any] | str]:
        if cmd == "status":
            if self.after:
                self.mode = self.after.pop(0)
            return True, {"mode": self.mode, "trajectory": None,
                          "estimate": {"p": list(self.position), "v": [0.0, 0.0, 0.0],
                                       "q": [1.0, 0.0, 0.0, 0.0], "healthy": True},
                          "mocap": {"rate_hz": 400.0, "age_ms": 1.2, "gaps": 0},
                          "dac": {"locked": True, "lost": False, "missed": 0},
                          "operator": {"timeout_s": self.operator_timeout, "age_s": None}}
        if cmd == "heartbeat":
            return True, {"mode": self.mode, "operator_timeout_s": self.operator_timeout}
        if cmd == "list":
            return True, {"trajectories": TRAJECTORIES}
        moves = {"arm": ({"IDLE"}, "ARMED"), "disarm": ({"ARMED", "LANDED"}, "IDLE"),
                 "takeoff": ({"ARMED", "LANDED"}, "TAKEOFF"),
                 "land": ({"TAKEOFF", "HOVER", "TRACKING", "LANDING"}, "LANDING"),
                 "abort": ({"TAKEOFF", "HOVER", "TRACKING", "LANDING"}, "RECOVERY"),
                 "hover": ({"TAKEOFF", "TRACKING"}, "HOVER"), "reset": ({"KILLED"}, "IDLE")}
        base = self.mode.split("(")[0]
        if cmd == "kill":
            self.mode = "KILLED"
            return True, {"mode": "KILLED", "from": base}
        if cmd == "fly":
            name = args.get("name")
            if base not in ("ARMED", "LANDED"):
                return False, f"fly refused in mode {self.mode}"
            if name not in [t["name"] for t in TRAJECTORIES]:
                return False, f"unknown trajectory {name!r}"
            self.mode = f"TRACKING({name})"
            return True, {"mode": self.mode, "from": base}
        allowed, to = moves[cmd]
        if base not in allowed:
            return False, f"{cmd} refused in mode {self.mode}"
        before, self.mode = self.mode, to
        return True, {"mode": to, "from": before}

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(8192)
            except TimeoutError:
                continue
            except OSError:
                return
            req = decode_request(data)
            if not verify_request(self.secret, req):
                self.unsigned += 1
                continue
            with self.lock:
                what = self.script.pop(0) if self.script else ""
                self.requests.append((req.cmd, dict(req.args)))
                if what == "silent":
                    continue
                if what == "forged":
                    rep = encode_reply(ControlReply(True, req.cmd, req.nonce, {}),
                                       b"another-secret-0123456789")
                elif what == "busy":
                    rep = encode_reply(ControlReply(False, req.cmd, req.nonce,
                                                    error="busy: request queue full, retry"),
                                       self.secret)
                else:
                    ok, result = self.handle(req.cmd, dict(req.args))
                    reply = (ControlReply(True, req.cmd, req.nonce, result=result)
                             if ok and isinstance(result, dict)
                             else ControlReply(False, req.cmd, req.nonce, error=str(result)))
                    rep = encode_reply(reply, self.secret)
            self.sock.sendto(rep, addr)

    def close(self) -> None:
        self._stop.set()
        self._t.join()
        self.sock.close()


def write_config(path: Path, address: tuple[str, int], secret: str = SECRET,
                 extra: str = "") -> Path:
    """A server config naming the control address and a secret file beside it."""
    key = path.parent / "control.key"
    key.write_text(secret + "\n")
    path.write_text(f'[network]\ncontrol = "{address[0]}:{address[1]}"\n'
                    f'[control]\nsecret_file = "control.key"\n{extra}')
    return path
