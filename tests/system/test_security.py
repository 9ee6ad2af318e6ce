"""Security of the control port against the real server process on loopback.

The unit-level checks of `flight_server.shell.controlport` (wrong / missing MAC, tampered
arguments, replay, stale timestamps, malformed datagrams, per-source rate limit, flood,
secret sources, loopback-only configs) are in tests/flight_server/test_controlport.py; here
the same refusals are checked end to end over UDP against `flight-server`, with the bound address
read from the kernel, and the server's output and flight log are searched for the secret.
"""

from __future__ import annotations

import json
import socket
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from protocol import REPO

sys.path.insert(0, str(REPO / "bench"))

from session import Session

from flight_server.shell import ControlConfig
from protocol import decode_reply, encode_request, make_request

pytestmark = [pytest.mark.integration, pytest.mark.timeout(90)]


def bound_udp(port: int) -> list[str]:
    """Local addresses (hex ip:port as in /proc/net/udp) bound to `port`."""
    out = []
    for table in ("/proc/net/udp", "/proc/net/udp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for ln in lines:
            local = ln.split()[1]
            if int(local.rsplit(":", 1)[1], 16) == port:
                out.append(local)
    return out


class Client:
    """One UDP source from `host` (a loopback address: each its own rate-limit bucket)."""

    def __init__(self, address: tuple[str, int], host: str = "127.0.0.1") -> None:
        self.address = address
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, 0))
        self.sock.settimeout(1.0)

    def ask(self, data: bytes, retries: int = 3) -> Any:
        for _ in range(retries):
            self.sock.sendto(data, self.address)
            try:
                return decode_reply(self.sock.recvfrom(70000)[0])
            except TimeoutError:
                continue
        raise AssertionError("no reply")

    def close(self) -> None:
        self.sock.close()


def test_server_refuses_bad_requests_and_never_logs_the_secret(tmp_path: Path) -> None:
    sess = Session(tmp_path, rt_priority=0)
    secret = sess.ctl_cfg.secret
    c = Client(sess.address)
    try:
        sess.start_emulator("nominal")
        sess.start_server()
        sess.wait_ready(60.0)
        # binds to loopback only (the shipped emulator config names no [control].bind)
        assert bound_udp(sess.address[1]) == [f"0100007F:{sess.address[1]:04X}"]
        ok = c.ask(encode_request(make_request(secret, "status")))
        assert ok.ok and ok.result["mode"] == "IDLE"
        # unauthenticated: another key, and no MAC at all
        r = c.ask(encode_request(make_request(b"guessed-secret-0123456789", "arm")))
        assert not r.ok and r.error.startswith("unauthenticated")
        obj = json.loads(encode_request(make_request(secret, "arm")))
        obj["mac"] = ""
        r = c.ask(json.dumps(obj).encode())
        assert not r.ok and "unauthenticated" in r.error
        # malformed
        for junk in (b"", b"\x00\xff" * 50, b'{"v":1,"cmd":"arm"}', b"[" * 3000):
            r = c.ask(junk)
            assert not r.ok and r.error
        # stale, and replayed: the same signed arm twice is obeyed once
        r = c.ask(encode_request(make_request(secret, "arm", ts=time.time() - 30.0)))
        assert not r.ok and "stale" in r.error
        arm = encode_request(make_request(secret, "arm"))
        assert c.ask(arm).ok
        r = c.ask(arm)
        assert not r.ok and "replayed" in r.error
        assert sess.mode() == "ARMED"
        assert c.ask(encode_request(make_request(secret, "disarm"))).ok
        # rate limit per source host: a burst of 200 from one host is cut at the bucket,
        # another host is served meanwhile
        flooder = Client(sess.address, host="127.0.0.2")
        try:
            for _ in range(200):
                flooder.sock.sendto(encode_request(make_request(secret, "status")),
                                    sess.address)
            assert c.ask(encode_request(make_request(secret, "status"))).ok
            time.sleep(0.5)
            replies = []
            flooder.sock.settimeout(0.2)
            while True:
                try:
                    replies.append(decode_reply(flooder.sock.recvfrom(70000)[0]))
                except TimeoutError:
                    break
        finally:
            flooder.close()
        served = [r for r in replies if r.ok]
        limited = [r for r in replies if not r.ok and (r.error or "").startswith(
            ("rate limited", "busy"))]
        # at most the bucket's burst plus its refill, and at least the source's share of
        # the request queue (an eighth: 8) when the burst arrives faster than it drains
        assert 8 <= len(served) <= 40 + 20
        assert limited and len(replies) < 120  # then dropped, not answered
        stats = sess.status()["server"]["control"]
        assert stats["rate_limited"] + stats["queue_full"] >= 200 - len(served) - 5
        for tag in ("unauthenticated", "replayed", "stale"):
            assert stats["refused"].get(tag, 0) >= 1, stats
        assert sess.stop_server() == 0
        sess.stop_emulator()
    finally:
        c.close()
        sess.close()
    needles = [secret, secret.hex().encode()]
    for path in (sess.server_out, sess.flight_log, sess.emulators[0].out):
        data = path.read_bytes()
        assert data, path
        for n in needles:
            assert n not in data, f"the secret appears in {path.name}"
    text = sess.server_out.read_text()
    assert "refused (unauthenticated)" in text  # the refusals are logged, the secret not


def test_shipped_configs_keep_the_port_on_loopback_and_the_secret_out_of_line() -> None:
    emu = ControlConfig.load(REPO / "configs" / "emulator.toml")
    assert emu.bind[0] == "127.0.0.1" and emu.address[0] == "127.0.0.1"
    assert emu.secret.decode() not in repr(emu)
    lab = (REPO / "configs" / "lab.toml").read_text()
    control = lab.split("[control]", 1)[1].split("\n[", 1)[0]
    assert "secret_file" in control or "secret_env" in control
    assert "\nsecret =" not in control and "\nbind" not in control


def test_valid_flood_from_a_few_sources_leaves_room_for_the_operator() -> None:
    """Signed, fresh requests (an insider's flood) from 4 hosts cannot fill the request
    queue: each host holds at most an eighth of it, so the operator's status is still
    served."""
    from flight_server.shell import ControlPort

    cfg = ControlConfig(address=("127.0.0.1", 0), bind=("127.0.0.1", 0),
                        secret=b"queue-share-secret-0123456789", queue=64, burst=40)
    sent: list[tuple[bytes, Any]] = []
    port = ControlPort(cfg, lambda cmd, args, now: (True, {"mode": "HOVER"}),
                       lambda d, a: sent.append((d, a)))
    wall = time.time()
    for _ in range(40):
        for src in range(4):
            port.on_datagram(encode_request(make_request(cfg.secret, "status", ts=wall)),
                             (f"127.0.2.{src}", 50000), 1.0)
    assert port.pending == 4 * 64 // 8
    operator = ("127.0.0.1", 40000)
    port.on_datagram(encode_request(make_request(cfg.secret, "status", ts=wall)), operator,
                     1.0)
    port.process(1.0, wall, max_n=1000)
    mine = [decode_reply(d) for d, a in sent if a == operator]
    assert len(mine) == 1 and mine[0].ok and mine[0].cmd == "status"
    assert port.stats.queue_full > 0
