"""FlightClient against a fake control server on a loopback UDP socket.

The fake decodes and MAC-checks each request with protocol.control (an unsigned or wrongly
signed one is recorded as such and not answered), keeps a small mode machine and answers
with replies signed with the secret, or as scripted: a forged ok, a busy reply, silence.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from flight_server.client import ControlError, FlightClient, NoReply, WaitTimeout, flightctl
from tests.support.fake_control import SECRET, FakeControlServer, write_config


@pytest.fixture
def fake() -> Iterator[FakeControlServer]:
    s = FakeControlServer()
    yield s
    s.close()


@pytest.fixture
def client(fake: FakeControlServer, tmp_path: Path) -> FlightClient:
    return FlightClient(write_config(tmp_path / "server.toml", fake.address), timeout=0.2,
                        retries=1)


def test_commands_are_signed_requests_and_return_the_result(
        fake: FakeControlServer, client: FlightClient) -> None:
    assert client.status()["mode"] == "IDLE"
    assert [t["name"] for t in client.list()] == ["saccade", "flip"]
    assert client.arm() == {"mode": "ARMED", "from": "IDLE"}
    assert client.fly("saccade", controller="baseline")["mode"] == "TRACKING(saccade)"
    assert client.land()["mode"] == "LANDING"
    assert client.abort()["mode"] == "RECOVERY"
    assert client.kill()["mode"] == "KILLED"
    assert fake.unsigned == 0
    assert fake.requests == [("status", {}), ("list", {}), ("arm", {}),
                             ("fly", {"name": "saccade", "controller": "baseline"}),
                             ("land", {}), ("abort", {}), ("kill", {})]


def test_takeoff_and_fly_arguments(fake: FakeControlServer, client: FlightClient) -> None:
    fake.mode = "ARMED"
    client.takeoff()
    fake.mode = "LANDED"
    client.fly("flip", rate_hz=500)
    assert fake.requests == [("takeoff", {}), ("fly", {"name": "flip", "rate_hz": 500})]


def test_a_refusal_raises_control_error_with_the_reason(fake: FakeControlServer,
                                                        client: FlightClient) -> None:
    with pytest.raises(ControlError) as exc:
        client.land()
    assert exc.value.cmd == "land"
    assert exc.value.reason == "land refused in mode IDLE"
    assert "land refused in mode IDLE" in str(exc.value)


def test_no_verified_reply_raises_no_reply(fake: FakeControlServer,
                                           client: FlightClient) -> None:
    fake.script = ["forged", "forged"]
    with pytest.raises(NoReply, match="2 reply"):
        client.kill()
    assert fake.mode == "IDLE" and len(fake.requests) == 2   # the forged ok is not believed


def test_a_lost_request_is_resent_and_busy_is_retried(fake: FakeControlServer,
                                                      client: FlightClient) -> None:
    fake.script = ["silent", "busy", "busy"]
    assert client.arm()["mode"] == "ARMED"
    assert [c for c, _ in fake.requests] == ["arm"] * 4


def test_a_wrong_secret_gets_no_reply(fake: FakeControlServer, tmp_path: Path) -> None:
    cfg = write_config(tmp_path / "other.toml", fake.address, secret="not-the-secret-0123")
    with pytest.raises(NoReply):
        FlightClient(cfg, timeout=0.1, retries=0).status()
    assert fake.unsigned == 1 and fake.requests == []


def test_wait_for_polls_until_the_mode(fake: FakeControlServer, client: FlightClient) -> None:
    fake.mode = "TAKEOFF"
    fake.after = ["TAKEOFF", "TAKEOFF", "HOVER"]
    st = client.wait_for("HOVER", timeout=5.0, poll=0.0)
    assert st["mode"] == "HOVER" and len(fake.requests) == 3
    fake.mode = "LANDED"
    client.fly("saccade")
    assert client.wait_for({"TRACKING", "LANDED"}, timeout=1.0)["mode"] == "TRACKING(saccade)"


def test_wait_for_times_out_with_the_last_status(fake: FakeControlServer,
                                                 client: FlightClient) -> None:
    with pytest.raises(WaitTimeout, match="mode IDLE after 0 s") as exc:
        client.wait_for("HOVER", timeout=0.0)
    assert exc.value.status["mode"] == "IDLE"


def test_connect_without_a_config(fake: FakeControlServer) -> None:
    c = FlightClient.connect(("0.0.0.0", fake.address[1]), SECRET.encode(), timeout=0.2)
    assert c.address == ("127.0.0.1", fake.address[1])
    assert c.status()["mode"] == "IDLE"
    assert SECRET not in repr(c)
    with pytest.raises(TypeError):
        FlightClient.connect(fake.address, SECRET.encode(), color="red")


def test_flightctl_shares_the_request_path() -> None:
    from flight_server.client import api

    assert flightctl.call is api.call and flightctl.NoReply is api.NoReply


class _SkewedServer:
    """The real control port (ControlPort + ControlServer) on loopback, served from a
    thread, its clock `skew` s ahead of this host's."""

    def __init__(self, skew: float) -> None:
        import threading
        import time

        from flight_server.shell import ControlConfig, ControlPort, ControlServer

        self.calls: list[str] = []
        self.skew = skew
        cfg = ControlConfig(address=("127.0.0.1", 0), bind=("127.0.0.1", 0),
                            secret=SECRET.encode())
        self.port = ControlPort(cfg, self._handle, lambda d, a: None,
                                wall_clock=lambda: time.time() + skew)
        self.server = ControlServer(self.port)
        self.address = self.server.sock.getsockname()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _handle(self, cmd: str, args: dict, now: float) -> tuple[bool, dict]:
        self.calls.append(cmd)
        return True, {"mode": "HOVER"}

    def _serve(self) -> None:
        import time

        while not self._stop.is_set():
            self.server.read()
            self.port.process(time.monotonic(), time.time() + self.skew)
            time.sleep(0.001)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.server.close()


@pytest.mark.parametrize("skew", [600.0, -3600.0])
def test_an_operator_clock_far_off_is_corrected_from_the_signed_replies(skew: float) -> None:
    """The first request, stamped with this host's clock, is refused as stale; its signed
    reply carries the server's clock, the request is re-sent at once with the corrected
    stamp and served; every later one is stamped right from the start."""
    from flight_server.client.api import server_clock

    srv = _SkewedServer(skew)
    try:
        c = FlightClient.connect(srv.address, SECRET.encode(), timeout=0.5, retries=1)
        assert c.status()["mode"] == "HOVER"
        assert srv.port.stats.refused.get("stale") == 1
        assert abs(server_clock(c.address).offset - skew) < 0.1
        c.arm()
        c.land()
        assert srv.calls == ["status", "arm", "land"]
        assert srv.port.stats.refused.get("stale") == 1
    finally:
        srv.close()


def test_a_request_overtaken_by_its_own_stream_is_resent_with_a_new_counter() -> None:
    """Two requests of this process's stream reordered on the wire: the server refuses the
    one not above the last counter it accepted, the client re-sends it once, and it is
    served."""
    from flight_server.client.api import process_stream

    srv = _SkewedServer(0.0)
    try:
        stream = process_stream()
        srv.port.guard.restore_stream(stream.id, stream._ctr + 1)  # a later one got there
        c = FlightClient.connect(srv.address, SECRET.encode(), timeout=0.5, retries=0)
        assert c.arm()["mode"] == "HOVER"
        assert srv.port.stats.refused.get("replayed") == 1
        assert srv.calls == ["arm"]
    finally:
        srv.close()
