"""Control port: authentication, replay, freshness, malformed input, rate limit, flood."""

from __future__ import annotations

import json
import socket
from pathlib import Path
from typing import Any

import pytest

from flight_server.shell import ControlConfig, ControlPort, ControlServer, TokenBucket
from protocol import ConfigError, decode_reply, encode_reply, encode_request, make_request
from protocol.control import verify_reply

SECRET = b"test-secret-0123456789abcdef"
WALL = 1_700_000_000.0
SRC = ("127.0.0.1", 40000)


class FakeCore:
    """Stands in for the core's request(): a tiny mode machine with refusals."""

    def __init__(self) -> None:
        self.mode = "IDLE"
        self.calls: list[tuple[str, dict]] = []

    def __call__(self, cmd: str, args: dict[str, Any], now: float) -> tuple[bool, Any]:
        self.calls.append((cmd, args))
        if cmd == "status":
            return True, {"mode": self.mode, "nan": float("nan")}
        if cmd == "arm":
            if self.mode != "IDLE":
                return False, f"cannot arm in mode {self.mode}"
            self.mode = "ARMED"
            return True, {"mode": self.mode}
        if cmd == "takeoff":
            if self.mode != "ARMED":
                return False, f"cannot take off in mode {self.mode} (arm first)"
            self.mode = "TAKEOFF"
            return True, {"mode": self.mode}
        if cmd == "reset":
            raise RuntimeError("boom")
        return False, f"unsupported: {cmd}"


def cfg(**kw: Any) -> ControlConfig:
    base: dict[str, Any] = {"address": ("127.0.0.1", 0), "bind": ("127.0.0.1", 0),
                            "secret": SECRET}
    base.update(kw)
    return ControlConfig(**base)


def make_port(**kw: Any) -> tuple[ControlPort, FakeCore, list[tuple[bytes, Any]]]:
    sent: list[tuple[bytes, Any]] = []
    core = FakeCore()
    port = ControlPort(cfg(**kw), core, lambda d, a: sent.append((d, a)))
    return port, core, sent


def req(cmd: str, args: dict | None = None, *, secret: bytes = SECRET, ts: float = WALL,
        nonce: str | None = None) -> bytes:
    return encode_request(make_request(secret, cmd, args, ts=ts, nonce=nonce))


def roundtrip(port: ControlPort, sent: list, data: bytes, now: float = 1.0,
              wall: float = WALL, src: Any = SRC) -> Any:
    n = len(sent)
    port.on_datagram(data, src, now)
    port.process(now, wall, max_n=100)
    assert len(sent) == n + 1, "every request is answered exactly once"
    return decode_reply(sent[-1][0])


def test_ok_and_refused_transition_names_mode() -> None:
    port, _core, sent = make_port()
    r = roundtrip(port, sent, req("status", nonce="a" * 32))
    assert r.ok and r.cmd == "status" and r.nonce == "a" * 32
    assert r.result == {"mode": "IDLE", "nan": None}
    r = roundtrip(port, sent, req("takeoff"))
    assert not r.ok and "IDLE" in (r.error or "")
    assert roundtrip(port, sent, req("arm")).ok
    r = roundtrip(port, sent, req("arm"))
    assert not r.ok and "ARMED" in (r.error or "")


def test_wrong_key_refused() -> None:
    port, core, sent = make_port()
    r = roundtrip(port, sent, req("arm", secret=b"another-secret-0123456789"))
    assert not r.ok and r.error is not None and r.error.startswith("unauthenticated")
    assert core.calls == []
    assert port.stats.refused["unauthenticated"] == 1


def test_no_key_refused() -> None:
    port, core, sent = make_port()
    obj = json.loads(req("arm"))
    del obj["mac"]
    r = roundtrip(port, sent, json.dumps(obj).encode())
    assert not r.ok and "unauthenticated" in (r.error or "")
    assert r.nonce == obj["nonce"] and r.cmd == "arm"
    obj["mac"] = ""
    r = roundtrip(port, sent, json.dumps(obj).encode())
    assert not r.ok and "unauthenticated" in (r.error or "")
    assert core.calls == []


def test_tampered_args_refused() -> None:
    port, _core, sent = make_port()
    obj = json.loads(req("arm", {"name": "hover"}))
    obj["args"]["name"] = "flip"
    r = roundtrip(port, sent, json.dumps(obj).encode())
    assert not r.ok and "unauthenticated" in (r.error or "")


def test_replay_refused() -> None:
    port, core, sent = make_port()
    data = req("arm")
    assert roundtrip(port, sent, data).ok
    r = roundtrip(port, sent, data, now=1.5, wall=WALL + 0.5)
    assert not r.ok and "replayed" in (r.error or "")
    assert len(core.calls) == 1


def test_stale_timestamp_refused() -> None:
    port, _core, sent = make_port(replay_window=5.0)
    r = roundtrip(port, sent, req("arm", ts=WALL - 6.0))
    assert not r.ok and "stale" in (r.error or "")
    r = roundtrip(port, sent, req("arm", ts=WALL + 6.0))
    assert not r.ok and "stale" in (r.error or "")
    assert roundtrip(port, sent, req("arm", ts=WALL - 4.0)).ok


@pytest.mark.parametrize("data", [
    b"", b"not json", b"[1,2]", b'{"v":1}', b"\xff\xfe", b'{"v":2,"cmd":"arm"}',
    b'{"v":1,"cmd":"arm","args":{},"ts":NaN,"nonce":"' + b"a" * 32 + b'","mac":"' +
    b"0" * 64 + b'"}',
    b"{" * 5000,
])
def test_malformed_answered(data: bytes) -> None:
    port, core, sent = make_port()
    r = roundtrip(port, sent, data)
    assert not r.ok and r.error
    assert core.calls == []


def test_unknown_command() -> None:
    port, _core, sent = make_port()
    obj = json.loads(req("arm"))
    obj["cmd"] = "selfdestruct"
    r = roundtrip(port, sent, json.dumps(obj).encode())
    assert not r.ok and "unknown_command" in (r.error or "")


def test_handler_exception_answered() -> None:
    port, _core, sent = make_port()
    r = roundtrip(port, sent, req("reset"))
    assert not r.ok and "internal error" in (r.error or "") and "boom" in (r.error or "")


def test_rate_limit_per_source() -> None:
    port, _core, sent = make_port(rate_per_s=10.0, burst=5, error_replies_per_s=2.0,
                                 queue=100)
    for _ in range(20):
        port.on_datagram(req("status"), SRC, 1.0)
    port.process(1.0, WALL, max_n=100)
    replies = [decode_reply(d) for d, _ in sent]
    ok = [r for r in replies if r.ok]
    limited = [r for r in replies if not r.ok]
    assert len(ok) == 5
    assert len(limited) == 2 and all("rate limited" in (r.error or "") for r in limited)
    assert all(r.nonce for r in limited)  # the client can match them
    assert port.stats.rate_limited == 15 and port.stats.dropped == 13
    # another host is not affected; another port of the same host shares its budget
    assert roundtrip(port, sent, req("status"), src=("127.0.0.2", 40001)).ok
    limited = port.stats.rate_limited
    port.on_datagram(req("status"), (SRC[0], SRC[1] + 1), 1.0)
    assert port.stats.rate_limited == limited + 1
    # tokens come back with time
    assert roundtrip(port, sent, req("status"), now=1.2).ok


def test_rate_limit_per_port_when_configured() -> None:
    port, _core, sent = make_port(rate_per_s=10.0, burst=5, queue=100, limit_by="port")
    for _ in range(20):
        port.on_datagram(req("status"), SRC, 1.0)
    port.process(1.0, WALL, max_n=100)
    assert port.stats.rate_limited == 15
    assert roundtrip(port, sent, req("status"), src=(SRC[0], SRC[1] + 1)).ok


def test_flood_bounded_work_and_legit_request_served() -> None:
    port, _core, sent = make_port(max_per_tick=4, queue=64)
    junk = req("status")
    flood_src = ("127.0.0.9", 50000)
    handled = 0
    legit_reply = None
    # 10,000 datagrams/s for 1 s of virtual time, 10 per 1 ms tick, plus one operator
    for tick in range(1000):
        now = 1.0 + tick * 1e-3
        for _ in range(10):
            port.on_datagram(junk, flood_src, now)
        if tick == 500:
            port.on_datagram(req("arm", ts=WALL + 0.5), SRC, now)
        n = port.process(now, WALL + tick * 1e-3)
        assert n <= 4
        handled += n
        assert port.pending <= 64
    for d, a in sent:
        if a == SRC:
            legit_reply = decode_reply(d)
    assert legit_reply is not None and legit_reply.ok
    assert port.stats.received == 10001
    # the flooder got what its bucket allows (burst + rate x 1 s), not 10,000
    assert handled <= 40 + 20 + 2
    assert len(sent) < 200


def test_token_bucket() -> None:
    b = TokenBucket(rate=2.0, burst=3, now=0.0)
    assert [b.take(0.0) for _ in range(4)] == [True, True, True, False]
    assert b.take(0.5) and not b.take(0.5)
    assert b.take(10.0) and b.tokens == 2.0


def test_over_udp_every_reply_decodes() -> None:
    core = FakeCore()
    port = ControlPort(cfg(), core, lambda d, a: None)
    server = ControlServer(port, clock=lambda: 1.0)
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client.settimeout(2.0)
    try:
        addr = server.sock.getsockname()
        import time

        cases = [req("status", ts=time.time()), b"garbage", req("arm", secret=b"x" * 20,
                                                                ts=time.time())]
        for data in cases:
            client.sendto(data, addr)
        server.sock.setblocking(True)
        server.sock.settimeout(2.0)
        for _ in cases:
            data, a = server.sock.recvfrom(8192)
            port.on_datagram(data, a, 1.0)
        port.process(1.0, time.time(), max_n=10)
        replies = [decode_reply(client.recvfrom(65536)[0]) for _ in cases]
        assert [r.ok for r in replies] == [True, False, False]
    finally:
        client.close()
        server.close()


def write_config(tmp_path: Path, control: str, network: str = "127.0.0.1:53999") -> Path:
    p = tmp_path / "c.toml"
    p.write_text(f'[network]\ncontrol = "{network}"\n[control]\n{control}\n')
    return p


def test_config_secret_sources(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    c = ControlConfig.load(write_config(tmp_path, 'secret = "0123456789abcdef0123"'))
    assert c.secret == b"0123456789abcdef0123" and c.bind == ("127.0.0.1", 53999)
    assert "0123456789abcdef0123" not in repr(c)
    (tmp_path / "key").write_text("fedcba9876543210fedc\n")
    c = ControlConfig.load(write_config(tmp_path, 'secret_file = "key"'))
    assert c.secret == b"fedcba9876543210fedc"
    monkeypatch.setenv("FLIGHT_SECRET_TEST", "envsecret-0123456789")
    c = ControlConfig.load(write_config(tmp_path, 'secret_env = "FLIGHT_SECRET_TEST"'))
    assert c.secret == b"envsecret-0123456789"


@pytest.mark.parametrize("control,network,match", [
    ("", "127.0.0.1:53999", "exactly one"),
    ('secret = "tiny-key"', "127.0.0.1:53999", "too short"),
    ('secret_env = "NO_SUCH_VARIABLE_FOR_TEST"', "127.0.0.1:53999", "not set"),
    ('secret_file = "missing"', "127.0.0.1:53999", "cannot read"),
    ('secret = "0123456789abcdef0123"', "10.0.0.5:53000", "not loopback"),
    ('secret = "0123456789abcdef0123"\nport = 5', "127.0.0.1:53999", "unknown key"),
])
def test_config_errors(tmp_path: Path, control: str, network: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match) as e:
        ControlConfig.load(write_config(tmp_path, control, network))
    assert "tiny-key" not in str(e.value) and "0123456789abcdef0123" not in str(e.value)


def test_explicit_bind_allows_other_interface(tmp_path: Path) -> None:
    c = ControlConfig.load(write_config(
        tmp_path, 'secret = "0123456789abcdef0123"\nbind = "0.0.0.0:53000"', "10.0.0.5:53000"))
    assert c.bind == ("0.0.0.0", 53000) and c.address == ("10.0.0.5", 53000)


def test_server_reads_in_slack_within_its_limits() -> None:
    """`ControlServer.read`: at most max_per_read datagrams, none after the first once the
    clock has passed `until`; the rest wait in the socket (or are dropped by the kernel)."""
    import time

    port = ControlPort(cfg(), FakeCore(), lambda d, a: None)
    now = [5.0]
    server = ControlServer(port, clock=lambda: now[0], max_per_read=16)
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        addr = server.sock.getsockname()
        for _ in range(30):
            client.sendto(b"garbage", addr)
        time.sleep(0.05)  # loopback delivery
        assert server.read() == 16  # no limit in time: max_per_read
        assert server.read(until=4.0) == 1  # past `until`: one datagram, progress only
        assert server.read(until=6.0) == 13  # before it: the rest
        assert server.read() == 0
        assert port.stats.received == 30
    finally:
        client.close()
        server.close()


# ----------------------------------------------------------------- signed replies, lane
def test_replies_are_signed_and_bound_to_the_nonce() -> None:
    port, _core, sent = make_port()
    port.on_datagram(req("status", nonce="b" * 32), SRC, 1.0)
    port.on_datagram(b"garbage", SRC, 1.0)
    port.process(1.0, WALL, max_n=10)
    for data, _ in sent:
        assert verify_reply(SECRET, data)
        assert not verify_reply(b"another-secret-0123456789", data)
    ok = sent[0][0]
    assert decode_reply(ok).nonce == "b" * 32
    forged = ok.replace(b"b" * 32, b"c" * 32)          # another request's nonce
    assert not verify_reply(SECRET, forged)
    assert not verify_reply(SECRET, encode_reply(decode_reply(ok)))   # unsigned
    assert not verify_reply(SECRET, req("status"))     # a request is no reply


class Recorder(FakeCore):
    def __call__(self, cmd: str, args: dict[str, Any], now: float) -> tuple[bool, Any]:
        self.calls.append((cmd, args))
        return True, {"mode": "HOVER"}


def _flood(port: ControlPort, now: float, *, signed: bool, ports: int = 64,
           per_port: int = 40, hosts: bool = True) -> None:
    """Junk (or signed status requests) from `ports` sources: one host each (hosts) or
    ports of the operator's host 127.0.0.1."""
    junk = [b"garbage", req("status", secret=b"wrong-secret-0123456789"),
            req("kill", secret=b"wrong-secret-0123456789"), b'{"cmd":"land"}']
    for i in range(per_port):
        for p in range(ports):
            src = (f"127.0.1.{p}", 50000) if hosts else ("127.0.0.1", 50000 + p)
            port.on_datagram(req("status") if signed else junk[(i + p) % len(junk)], src,
                             now)


@pytest.mark.parametrize("signed", [False, True])
def test_land_and_kill_are_served_first_under_a_flood_from_64_hosts(signed: bool) -> None:
    """Junk, or signed requests, from 64 hosts at their full burst fill the general queue;
    the operator's land and kill are still served in the very next process call, ahead of
    everything, while its status gets "busy"."""
    sent: list[tuple[bytes, Any]] = []
    core = Recorder()
    port = ControlPort(cfg(), core, lambda d, a: sent.append((d, a)))
    _flood(port, 1.0, signed=signed)
    assert port.pending == 64 and port.pending_safety == 0   # bad-MAC kills stayed out
    operator = ("127.0.0.1", 40000)
    for cmd in ("status", "land", "kill"):
        port.on_datagram(req(cmd, ts=WALL + 0.1), operator, 1.001)
    _flood(port, 1.001, signed=signed, per_port=1)
    port.process(1.001, WALL + 0.1, max_n=1)
    mine = [decode_reply(d) for d, a in sent if a == operator]
    assert [(r.cmd, r.ok) for r in mine] == [("status", False), ("land", True),
                                             ("kill", True)]
    assert (mine[0].error or "").startswith("busy")
    assert [c for c, _ in core.calls[:2]] == ["land", "kill"]
    assert port.stats.priority == 2


@pytest.mark.parametrize("signed", [False, True])
def test_a_flood_from_the_operators_own_host_holds_one_share(signed: bool) -> None:
    """64 ports of the operator's host flooding at full rate hold one host's budget and an
    eighth of the queue: the host's land and kill still go first, though its bucket is
    empty, and another host's status is served."""
    sent: list[tuple[bytes, Any]] = []
    core = Recorder()
    port = ControlPort(cfg(), core, lambda d, a: sent.append((d, a)))
    _flood(port, 1.0, signed=signed, hosts=False)
    assert port.pending == 8 and port.pending_safety == 0
    # one bucket (burst 40) for all 2,560: the rest rate limited, refused at the lane's door
    # (bad-MAC kills), or, once a port has failed its checks unverified_burst times, shed
    st = port.stats
    assert st.rate_limited + st.refused.get("unauthenticated", 0) + st.unverified_shed == \
        64 * 40 - 40
    assert (st.unverified_shed > 0) == (not signed)   # signed requests are never shed
    operator, other = ("127.0.0.1", 40000), ("127.0.0.2", 40000)
    for cmd in ("status", "land", "kill"):
        port.on_datagram(req(cmd, ts=WALL + 0.1), operator, 1.001)
    port.on_datagram(req("status", ts=WALL + 0.1), other, 1.001)
    port.process(1.001, WALL + 0.1, max_n=64)
    mine = [decode_reply(d) for d, a in sent if a == operator]
    # its status was over the host's buckets (dropped, unanswered); land and kill served
    assert [(r.cmd, r.ok) for r in mine] == [("land", True), ("kill", True)]
    assert [c for c, _ in core.calls[:2]] == ["land", "kill"]
    assert [decode_reply(d).ok for d, a in sent if a == other] == [True]


def test_forged_safety_datagrams_beyond_the_budget_are_shed_unchecked(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Bad-MAC kills and undecodable lands from one host and port: the first
    unverified_burst are checked (refused unauthenticated), the rest are dropped without
    decoding until the budget refills; the operator's own socket on the same host, whose
    requests verify, keeps its land, and a signed one never costs a token."""
    import flight_server.shell.controlport as cp

    decoded = [0]
    real = cp.decode_request

    def counting(data: bytes) -> Any:
        decoded[0] += 1
        return real(data)

    monkeypatch.setattr(cp, "decode_request", counting)
    sent: list[tuple[bytes, Any]] = []
    core = Recorder()
    port = ControlPort(cfg(unverified_per_s=10.0, unverified_burst=5), core,
                       lambda d, a: sent.append((d, a)))
    forger, operator = ("127.0.0.1", 50000), ("127.0.0.1", 40000)
    forged = [req("kill", secret=b"wrong-secret-0123456789"), b'{"cmd":"land", "x": ']
    for i in range(200):
        port.on_datagram(forged[i % 2], forger, 1.0)
    st = port.stats
    assert decoded[0] == 5 and st.unverified_shed == 195
    assert st.refused.get("unauthenticated", 0) == 3   # the 3 bad-MAC kills checked
    # the operator on the same host: signed, so checked and served, however often
    for _ in range(12):
        port.on_datagram(req("land", ts=WALL + 0.1), operator, 1.001)
    assert port.pending_safety == 12 and st.unverified_shed == 195
    # 0.25 s later the forger's budget holds 2.5 tokens again: 2 more are checked
    for _ in range(10):
        port.on_datagram(forged[0], forger, 1.25)
    assert decoded[0] == 5 + 12 + 2 and st.unverified_shed == 195 + 8
    port.process(1.25, WALL + 0.1, max_n=64)
    assert [c for c, _ in core.calls] == ["land"] * 12


def test_config_reads_the_unverified_budget(tmp_path: Path) -> None:
    c = ControlConfig.load(write_config(
        tmp_path, 'secret = "0123456789abcdef0123"\nunverified_per_s = 5.0\n'
                  'unverified_burst = 3'))
    assert (c.unverified_per_s, c.unverified_burst) == (5.0, 3)
    with pytest.raises(ConfigError, match="unverified_burst"):
        ControlConfig.load(write_config(
            tmp_path, 'secret = "0123456789abcdef0123"\nunverified_burst = 0'))


def test_a_replayed_safety_request_never_enters_the_lane() -> None:
    """A captured land sent again, while waiting or after it was served, is refused as it
    is read (the lane holds each nonce once), the replies within the error budget."""
    port, core, sent = make_port(error_replies_per_s=2.0)
    land = req("land")
    for _ in range(100):
        port.on_datagram(land, SRC, 1.0)
    assert port.pending_safety == 1
    port.process(1.0, WALL)
    for _ in range(100):
        port.on_datagram(land, SRC, 1.01)
    assert port.pending_safety == 0
    assert [c for c, _ in core.calls] == ["land"]
    assert port.stats.refused["replayed"] == 199
    assert len(sent) <= 1 + 3      # the served one, then the error budget (burst 2, +1)


def test_the_safety_lane_takes_only_signed_safety_requests() -> None:
    port, _core, sent = make_port(priority_queue=2)
    port.on_datagram(req("kill", secret=b"wrong-secret-0123456789"), SRC, 1.0)
    assert port.pending_safety == 0 and port.pending == 0      # refused at once
    assert "unauthenticated" in (decode_reply(sent[-1][0]).error or "")
    obj = json.loads(req("status"))
    obj["args"] = {"cmd": "kill"}                   # names kill, but is a status request
    port.on_datagram(json.dumps(obj).encode(), SRC, 1.0)
    assert port.pending == 1 and port.pending_safety == 0
    for _ in range(3):
        port.on_datagram(req("abort"), SRC, 1.0)
    assert port.pending_safety == 2 and port.stats.priority_full == 1
    assert "busy" in (decode_reply(sent[-1][0]).error or "")


def test_a_kill_off_the_clock_is_accepted_once() -> None:
    """An operator PC an hour off: its kill is obeyed (signed, never seen), a replay of it
    is refused; other commands off the clock stay stale."""
    port, core, sent = make_port(replay_window=5.0)
    kill = req("kill", ts=WALL - 3600.0)
    core.mode = "HOVER"
    r = roundtrip(port, sent, kill)
    assert r.cmd == "kill" and core.calls == [("kill", {})]
    r = roundtrip(port, sent, kill, now=2.0, wall=WALL + 1.0)
    assert not r.ok and "replayed" in (r.error or "")
    r = roundtrip(port, sent, req("land", ts=WALL - 3600.0))
    assert not r.ok and "stale" in (r.error or "")
    assert len(core.calls) == 1


def test_replay_protection_survives_a_restart(tmp_path: Path) -> None:
    """The accepted nonces are journalled: a new port (a restarted server) on the same
    journal refuses a request the old one served while it is inside the window, and a
    kill for good; the journal is compacted to what is still remembered."""
    state = tmp_path / "state" / "control-replay.txt"
    sent: list[tuple[bytes, Any]] = []
    core = Recorder()
    port = ControlPort(cfg(replay_state=state), core, lambda d, a: sent.append((d, a)),
                       wall=WALL)
    arm, kill = req("arm"), req("kill")
    assert roundtrip(port, sent, arm).ok and roundtrip(port, sent, kill).ok
    assert len(state.read_text().splitlines()) == 2
    again = ControlPort(cfg(replay_state=state), core, lambda d, a: sent.append((d, a)),
                        wall=WALL + 2.0)
    for data in (arm, kill):
        r = roundtrip(again, sent, data, wall=WALL + 2.0)
        assert not r.ok and "replayed" in (r.error or "")
    later = ControlPort(cfg(replay_state=state), core, lambda d, a: sent.append((d, a)),
                        wall=WALL + 100.0)
    assert len(state.read_text().splitlines()) == 1          # the arm's nonce expired
    r = roundtrip(later, sent, kill, wall=WALL + 100.0)
    assert not r.ok and "replayed" in (r.error or "")
    assert [c for c, _ in core.calls] == ["arm", "kill"]


def test_replay_state_defaults_to_the_log_dir(tmp_path: Path) -> None:
    p = tmp_path / "c.toml"
    p.write_text('[network]\ncontrol = "127.0.0.1:53999"\n[server]\nlog_dir = "logs"\n'
                 '[control]\nsecret = "0123456789abcdef0123"\n')
    assert ControlConfig.load(p).replay_state == tmp_path / "logs" / "control-replay.txt"
    p.write_text('[network]\ncontrol = "127.0.0.1:53999"\n[server]\nlog_dir = "logs"\n'
                 '[control]\nsecret = "0123456789abcdef0123"\nreplay_state = ""\n')
    assert ControlConfig.load(p).replay_state is None


STREAM = "0123456789abcdef"


def sreq(cmd: str, ctr: int, *, ts: float = WALL, stream: str = STREAM) -> bytes:
    """A request of sender stream `stream` with counter `ctr` (a new nonce each call)."""
    return encode_request(make_request(SECRET, cmd, ts=ts, stream=stream, ctr=ctr))


def test_a_stream_counter_refuses_old_requests_for_good(tmp_path: Path) -> None:
    """A request not above its stream's last counter is refused, whatever its nonce and
    timestamp, also by a server restarted an hour later on the same journal; other streams
    and requests without a stream are unaffected."""
    state = tmp_path / "control-replay.txt"
    sent: list[tuple[bytes, Any]] = []
    core = Recorder()
    port = ControlPort(cfg(replay_state=state), core, lambda d, a: sent.append((d, a)),
                       wall=WALL)
    assert roundtrip(port, sent, sreq("arm", 5)).ok
    for ctr in (5, 4):
        r = roundtrip(port, sent, sreq("status", ctr))
        assert not r.ok and (r.error or "").startswith(
            "replayed request: counter"), r.error
    assert roundtrip(port, sent, sreq("status", 6)).ok
    assert roundtrip(port, sent, sreq("status", 1, stream="f" * 16)).ok
    assert roundtrip(port, sent, req("status")).ok
    later = WALL + 3600.0
    again = ControlPort(cfg(replay_state=state), core, lambda d, a: sent.append((d, a)),
                        wall=later)
    r = roundtrip(again, sent, sreq("arm", 6, ts=later), wall=later)
    assert not r.ok and "counter 6 not above its stream's last 6" in (r.error or "")
    assert roundtrip(again, sent, sreq("status", 7, ts=later), wall=later).ok
    assert [c for c, _ in core.calls] == ["arm", "status", "status", "status", "status"]
    assert again.stats.refused["replayed"] == 1


def test_safety_requests_are_exempt_from_the_stream_order() -> None:
    """A land or kill that lost a race on the wire to a later request of its own stream is
    still obeyed (once: its nonce)."""
    sent: list[tuple[bytes, Any]] = []
    core = Recorder()
    port = ControlPort(cfg(), core, lambda d, a: sent.append((d, a)))
    assert roundtrip(port, sent, sreq("status", 10)).ok
    land = sreq("land", 9)
    assert roundtrip(port, sent, land).ok
    assert roundtrip(port, sent, sreq("kill", 8)).ok
    assert [c for c, _ in core.calls] == ["status", "land", "kill"]
    r = roundtrip(port, sent, land)
    assert not r.ok and "nonce already used" in (r.error or "")
    assert roundtrip(port, sent, sreq("status", 11)).ok


def test_stream_fields_are_signed_and_checked() -> None:
    """The stream and counter are under the MAC; a bad stream id or counter is malformed."""
    good = json.loads(sreq("status", 3))
    port, _core, sent = make_port(unverified_burst=16)   # seven bad ones from one address
    tampered = dict(good, ctr=4)
    r = roundtrip(port, sent, json.dumps(tampered).encode())
    assert not r.ok and "bad MAC" in (r.error or "")
    for bad in ({"ctr": 0}, {"ctr": True}, {"ctr": 2**53 + 1}, {"stream": "ABCDEF0123456789"},
                {"stream": "abc"}):
        r = roundtrip(port, sent, json.dumps(dict(good, **bad)).encode())
        assert not r.ok and "stream must be" in (r.error or ""), (bad, r.error)
    lone = {k: v for k, v in good.items() if k != "ctr"}
    r = roundtrip(port, sent, json.dumps(lone).encode())
    assert not r.ok and "go together" in (r.error or "")
    with pytest.raises(ValueError):
        make_request(SECRET, "status", stream="xyz", ctr=1)


def test_replies_carry_the_server_clock_under_the_mac() -> None:
    sent: list[tuple[bytes, Any]] = []
    port = ControlPort(cfg(), FakeCore(), lambda d, a: sent.append((d, a)),
                       wall_clock=lambda: WALL + 0.25)
    data = req("status")
    port.on_datagram(data, SRC, 1.0)
    port.process(1.0, WALL)
    raw = sent[-1][0]
    assert verify_reply(SECRET, raw) and decode_reply(raw).ts == WALL + 0.25
    forged = raw.replace(b'"ts":1700000000.25', b'"ts":1700000099.25')
    assert forged != raw and not verify_reply(SECRET, forged)
