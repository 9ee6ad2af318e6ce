"""The web console over HTTP (starlette's TestClient) against a fake control server.

Each button's POST becomes one request signed by the console (the fake verifies the MAC);
a POST without the session's CSRF token, or off loopback without a login, reaches nothing.
"""

from __future__ import annotations

import io
import re
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from starlette.applications import Starlette
from starlette.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from flight_server.client import FlightClient
from flight_server.console import (
    COOKIE,
    ConsoleSettings,
    ReferenceLibrary,
    Sessions,
    Telemetry,
    create_app,
    main,
    references_dir,
)
from protocol import REPO, load_reference
from tests.support.fake_control import SECRET, FakeControlServer, write_config

LOGIN_SECRET = "console-login-secret-0123456789"
BASE = "http://127.0.0.1:8080"
WS = "ws://127.0.0.1:8080/ws"


@pytest.fixture
def fake() -> Iterator[FakeControlServer]:
    s = FakeControlServer()
    yield s
    s.close()


@pytest.fixture
def config(fake: FakeControlServer, tmp_path: Path) -> Path:
    return write_config(tmp_path / "server.toml", fake.address,
                        extra=f'[paths]\nreferences = "{REPO / "references"}"\n')


def make_app(config: Path, login: str | None = None, loopback: bool = True) -> Starlette:
    client = FlightClient(config, timeout=0.2, retries=1)
    poller = FlightClient(config, timeout=0.2, retries=0, busy_for=0.2)
    return create_app(client, Telemetry(poller, poll=0.02),
                      ReferenceLibrary(references_dir(config)),
                      Sessions(login.encode() if login else None),
                      ConsoleSettings(push=0.02, loopback=loopback))


def csrf_of(page: str) -> str:
    m = re.search(r'<meta name="csrf-token" content="([0-9a-f]+)">', page)
    assert m is not None, page[:300]
    return m.group(1)


@pytest.fixture
def browser(config: Path) -> Iterator[tuple[TestClient, str]]:
    """A client that loaded the page (its session cookie) and the page's CSRF token."""
    with TestClient(make_app(config), base_url=BASE) as c:
        r = c.get("/")
        assert r.status_code == 200
        yield c, csrf_of(r.text)


def test_the_page_has_its_elements_and_a_strict_httponly_cookie(config: Path) -> None:
    with TestClient(make_app(config), base_url=BASE) as c:
        r = c.get("/")
    assert r.status_code == 200
    for tid in ("mode", "estimate-p", "btn-arm", "btn-takeoff", "btn-land", "btn-abort",
                "btn-kill", "view-xy", "view-xz", "library"):
        assert f'data-testid="{tid}"' in r.text
    cookie = r.headers["set-cookie"]
    assert cookie.startswith(COOKIE + "=")
    assert "HttpOnly" in cookie and "SameSite=strict" in cookie.replace("Strict", "strict")
    assert r.headers["x-frame-options"] == "DENY"
    assert "frame-ancestors 'none'" in r.headers["content-security-policy"]
    assert SECRET not in r.text


def test_buttons_send_the_signed_requests(browser: tuple[TestClient, str],
                                          fake: FakeControlServer) -> None:
    c, csrf = browser
    h = {"X-CSRF-Token": csrf}
    assert c.post("/api/arm", headers=h).json() == {
        "ok": True, "cmd": "arm", "result": {"mode": "ARMED", "from": "IDLE"}}
    for cmd in ("takeoff", "land", "abort", "kill", "reset", "arm"):
        assert c.post(f"/api/{cmd}", headers=h).json()["ok"], cmd
    r = c.post("/api/fly", headers=h, json={"name": "saccade", "controller": "baseline"})
    assert r.json()["result"]["mode"] == "TRACKING(saccade)"
    assert fake.commands() == ["arm", "takeoff", "land", "abort", "kill", "reset", "arm", "fly"]
    fly = [a for cmd, a in fake.requests if cmd == "fly"]
    assert fly == [{"name": "saccade", "controller": "baseline"}]
    assert fake.unsigned == 0


def test_a_refusal_passes_the_servers_reason(browser: tuple[TestClient, str],
                                             fake: FakeControlServer) -> None:
    c, csrf = browser
    r = c.post("/api/land", headers={"X-CSRF-Token": csrf})
    assert r.status_code == 409
    assert r.json() == {"ok": False, "error": "land refused in mode IDLE"}
    r = c.post("/api/fly", headers={"X-CSRF-Token": csrf}, json={"name": "nowhere"})
    assert r.status_code == 409 and r.json()["error"] == "fly refused in mode IDLE"
    bad = c.post("/api/fly", headers={"X-CSRF-Token": csrf},
                 json={"name": "saccade", "controller": "magic"})
    assert bad.status_code == 400
    assert c.post("/api/status", headers={"X-CSRF-Token": csrf}).status_code == 404
    assert fake.commands() == ["land", "fly"]


def test_no_reply_is_a_504(browser: tuple[TestClient, str], fake: FakeControlServer) -> None:
    c, csrf = browser
    fake.script = ["silent"] * 50
    r = c.post("/api/kill", headers={"X-CSRF-Token": csrf})
    assert r.status_code == 504 and "no reply" in r.json()["error"]


def test_csrf_is_refused(browser: tuple[TestClient, str], fake: FakeControlServer,
                         config: Path) -> None:
    c, csrf = browser
    assert c.post("/api/kill").status_code == 403
    assert c.post("/api/arm", headers={"X-CSRF-Token": "0" * 64}).status_code == 403
    # another session's token does not do for this one
    other = TestClient(c.app, base_url=BASE)
    other_csrf = csrf_of(other.get("/").text)
    assert c.post("/api/arm", headers={"X-CSRF-Token": other_csrf}).status_code == 403
    # the token without the session cookie (a cross-site request carries no Strict cookie)
    c.cookies.clear()
    assert c.post("/api/arm", headers={"X-CSRF-Token": csrf}).status_code == 401
    assert fake.commands() == []


def test_host_header_must_name_the_console_on_loopback(config: Path) -> None:
    with TestClient(make_app(config), base_url="http://rebound.example:8080") as c:
        assert c.get("/").status_code == 400


def test_login_required_off_loopback(config: Path, fake: FakeControlServer) -> None:
    app = make_app(config, login=LOGIN_SECRET, loopback=False)
    with TestClient(app, base_url="http://10.0.0.5:8080") as c:
        r = c.get("/", follow_redirects=False)
        assert r.status_code == 303 and r.headers["location"] == "/login"
        assert c.get("/api/state").status_code == 401
        assert c.get("/api/library").status_code == 401
        form = c.get("/login").text
        token = re.search(r'name="csrf" value="([0-9a-f]+)"', form)
        assert token is not None
        assert c.post("/api/arm", headers={"X-CSRF-Token": token.group(1)}).status_code == 401
        with pytest.raises(WebSocketDisconnect) as closed, \
                c.websocket_connect("ws://10.0.0.5:8080/ws") as ws:
            ws.receive_json()
        assert closed.value.code == 1008
        assert c.post("/login", data={"csrf": "0" * 64, "secret": LOGIN_SECRET},
                      follow_redirects=False).status_code == 403
        assert c.post("/login", data={"csrf": token.group(1), "secret": "wrong"},
                      follow_redirects=False).status_code == 403
        before = c.cookies.get(COOKIE)
        r = c.post("/login", data={"csrf": token.group(1), "secret": LOGIN_SECRET},
                   follow_redirects=False)
        assert r.status_code == 303 and "HttpOnly" in r.headers["set-cookie"]
        assert c.cookies.get(COOKIE) != before      # a new session token on login
        page = c.get("/")
        assert page.status_code == 200
        assert c.post("/api/arm", headers={"X-CSRF-Token": csrf_of(page.text)}).json()["ok"]
    assert fake.commands() == ["arm"]


def test_failed_logins_are_limited(config: Path) -> None:
    app = make_app(config, login=LOGIN_SECRET, loopback=False)
    with TestClient(app, base_url="http://10.0.0.5:8080") as c:
        token = re.search(r'name="csrf" value="([0-9a-f]+)"', c.get("/login").text)
        assert token is not None
        codes = [c.post("/login", data={"csrf": token.group(1), "secret": f"guess{i}"},
                        follow_redirects=False).status_code for i in range(6)]
        right = c.post("/login", data={"csrf": token.group(1), "secret": LOGIN_SECRET},
                       follow_redirects=False)
    assert codes == [403] * 5 + [429]
    assert right.status_code == 429


def test_the_websocket_pushes_status_and_the_flown_path(browser: tuple[TestClient, str],
                                                        fake: FakeControlServer) -> None:
    c, _ = browser
    fake.mode = "HOVER"
    seen: list[list[float]] = []
    with c.websocket_connect(WS, headers={"origin": BASE}) as ws:
        for i in range(40):
            fake.position = [0.01 * i, 0.0, 0.5]
            msg = ws.receive_json()
            seen += msg["path"]
            if len(seen) >= 5:
                break
    assert msg["status"]["mode"] == "HOVER" and msg["error"] is None
    assert msg["flight"] == 1
    assert len(seen) >= 5 and all(p[2] == 0.5 for p in seen)
    assert [p[0] for p in seen] == sorted(p[0] for p in seen)   # sent once each, in order


def test_a_websocket_from_another_origin_is_refused(browser: tuple[TestClient, str]) -> None:
    c, _ = browser
    with pytest.raises(WebSocketDisconnect) as closed, \
            c.websocket_connect(WS, headers={"origin": "http://evil.example"}) as ws:
        ws.receive_json()
    assert closed.value.code == 1008


def test_an_open_page_sends_heartbeats_when_the_server_asks_for_them(
        config: Path, fake: FakeControlServer) -> None:
    """No page, or no operator watchdog on the server: no heartbeat. A page open on a server
    with a 0.2 s timeout: a heartbeat every 50 ms or so; closed: they stop."""
    app = make_app(config)
    with TestClient(app, base_url=BASE) as c:
        c.get("/")
        time.sleep(0.3)
        with c.websocket_connect(WS, headers={"origin": BASE}) as ws:
            for _ in range(10):
                ws.receive_json()
            assert "heartbeat" not in fake.commands()      # the watchdog is off
            fake.operator_timeout = 0.2
            t0 = time.monotonic()
            while time.monotonic() - t0 < 0.6:
                ws.receive_json()
        n_open = fake.commands().count("heartbeat")
        time.sleep(0.4)
        n_closed = fake.commands().count("heartbeat")
    assert 4 <= n_open <= 14, n_open             # ~0.55 s / 0.05 s, on a loaded host fewer
    assert n_closed <= n_open + 1                # at most one in flight when the page closed


def test_telemetry_starts_a_path_per_flight() -> None:
    t = Telemetry(FlightClient.connect(("127.0.0.1", 9), SECRET.encode()), max_path=3)

    def st(mode: str, x: float) -> dict:
        return {"mode": mode, "estimate": {"p": [x, 0.0, 0.1]}}

    t.update(st("ARMED", 0.0))
    assert t.snapshot().flight == 0 and t.path_since(0, 0)[2] == []
    for i, m in enumerate(["TAKEOFF", "HOVER", "TRACKING(saccade)", "LANDING"]):
        t.update(st(m, float(i)))
    flight, first, path = t.path_since(-1, 0)
    assert flight == 1 and first == 1 and [p[0] for p in path] == [1.0, 2.0, 3.0]
    assert t.path_since(1, 3)[1:] == (3, [[3.0, 0.0, 0.1]])
    t.update(st("LANDED", 9.0))
    t.update(None, "no reply")
    assert t.snapshot().error == "no reply" and t.snapshot().status["mode"] == "LANDED"
    t.update(st("TAKEOFF", 5.0))
    assert t.path_since(1, 4) == (2, 0, [[5.0, 0.0, 0.1]])


def test_the_desired_path_is_read_from_the_references(browser: tuple[TestClient, str]) -> None:
    c, _ = browser
    r = c.get("/api/reference/saccade")
    assert r.status_code == 200
    ref = r.json()
    art = load_reference(REPO / "references" / "saccade.npz")
    p = np.array(ref["p"])
    assert p.shape[1] == 3 and 50 <= len(p) <= 401
    np.testing.assert_allclose(p[0], art.x[0, 0:3], atol=1e-4)
    np.testing.assert_allclose(p[-1], art.x[-1, 0:3], atol=1e-4)
    assert c.get("/api/reference/nowhere").status_code == 404
    assert c.get("/api/reference/..%2Fconfigs%2Femulator").status_code == 404
    lib = c.get("/api/library").json()
    assert [t["name"] for t in lib["trajectories"]] == ["saccade", "flip"]


def test_cli_refuses_a_non_loopback_bind_without_a_login(config: Path, tmp_path: Path) -> None:
    err = io.StringIO()
    assert main(["--config", str(config), "--bind", "0.0.0.0"], err=err) == 2
    assert "--login-secret-file" in err.getvalue()
    same = tmp_path / "same.key"
    same.write_text(SECRET)
    err = io.StringIO()
    assert main(["--config", str(config), "--bind", "0.0.0.0", "--login-secret-file",
                 str(same)], err=err) == 2
    assert "must not be the control secret" in err.getvalue()
    short = tmp_path / "short.key"
    short.write_text("tiny")
    err = io.StringIO()
    assert main(["--config", str(config), "--login-secret-file", str(short)], err=err) == 2
    assert "too short" in err.getvalue()
    assert SECRET not in err.getvalue()
