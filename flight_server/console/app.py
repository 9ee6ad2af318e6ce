"""The console's ASGI app (starlette): the page, its actions, the live status.

Routes: `/` the page, `/login` and `/logout`, `/static/console.{js,css}`, `/api/state`
(one snapshot), `/api/library` (the server's `list`), `/api/reference/NAME` (a desired
path), POST `/api/CMD` (one control request, signed by this process with the server's
secret: the browser never holds it), and the websocket `/ws` (the status every `push` s
and the flown path as it grows). A POST needs the session's CSRF token; with a login
secret every route but the login and the static files needs a logged-in session. On
loopback the Host header must name the console (no DNS rebinding); a websocket's Origin,
when sent, must be the page's own.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import urllib.parse
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from typing import Any

from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.middleware import Middleware
from starlette.middleware.trustedhost import TrustedHostMiddleware
from starlette.requests import Request
from starlette.responses import HTMLResponse, JSONResponse, RedirectResponse, Response
from starlette.routing import Route, WebSocketRoute
from starlette.websockets import WebSocket, WebSocketDisconnect

from flight_server.client import ControlError, FlightClient, NoReply
from flight_server.console.auth import COOKIE, CSRF_HEADER, Session, Sessions
from flight_server.console.page import CSS, JS, index_html, login_html
from flight_server.console.telemetry import NAME, ReferenceLibrary, Telemetry

COMMANDS = ("arm", "disarm", "takeoff", "hover", "fly", "land", "abort", "kill", "reset")
"""Control requests the page may send (status and list have routes of their own)."""
CONTROLLERS = ("nn", "baseline")
SECURITY_HEADERS = {
    "Content-Security-Policy": "default-src 'self'; img-src 'self' data:; "
                               "frame-ancestors 'none'; form-action 'self'",
    "X-Frame-Options": "DENY",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "Cache-Control": "no-store",
}
MAX_FORM = 4096  # bytes of a login or logout form
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1", "[::1]")


@dataclass(frozen=True)
class ConsoleSettings:
    """push: s between websocket updates. loopback: the console listens on loopback only
    (the Host header is then checked). hosts: further Host names accepted there."""

    push: float = 0.2
    loopback: bool = True
    hosts: tuple[str, ...] = ()


def _headers(resp: Response) -> Response:
    for k, v in SECURITY_HEADERS.items():
        resp.headers[k] = v
    return resp


def create_app(client: FlightClient, telemetry: Telemetry, references: ReferenceLibrary,
               sessions: Sessions, settings: ConsoleSettings | None = None) -> Starlette:
    """The console app; `telemetry` polls while the app runs (its lifespan)."""
    cfg = settings or ConsoleSettings()

    def session_of(request: Request | WebSocket) -> Session | None:
        return sessions.get(request.cookies.get(COOKIE))

    def set_cookie(resp: Response, s: Session) -> None:
        resp.set_cookie(COOKIE, s.token, max_age=int(sessions.max_age), path="/",
                        httponly=True, samesite="strict")

    def authed(request: Request | WebSocket) -> Session | None:
        s = session_of(request)
        return s if s is not None and s.authed else None

    async def form(request: Request) -> dict[str, str]:
        """An url-encoded form's fields (the first value of each; at most MAX_FORM bytes)."""
        body = await request.body()
        if len(body) > MAX_FORM:
            return {}
        try:
            fields = urllib.parse.parse_qs(body.decode("utf-8", "replace"), max_num_fields=8)
        except ValueError:
            return {}
        return {k: v[0] for k, v in fields.items() if v}

    def refused(status: int, error: str) -> Response:
        return _headers(JSONResponse({"ok": False, "error": error}, status_code=status))

    async def index(request: Request) -> Response:
        s, new = sessions.get_or_create(request.cookies.get(COOKIE))
        if not s.authed:
            resp: Response = RedirectResponse("/login", status_code=303)
        else:
            resp = HTMLResponse(index_html(s.csrf, sessions.login_required))
        if new:
            set_cookie(resp, s)
        return _headers(resp)

    async def login_page(request: Request) -> Response:
        s, new = sessions.get_or_create(request.cookies.get(COOKIE))
        if s.authed:
            resp: Response = RedirectResponse("/", status_code=303)
        else:
            resp = HTMLResponse(login_html(s.csrf))
        if new:
            set_cookie(resp, s)
        return _headers(resp)

    async def login(request: Request) -> Response:
        s = session_of(request)
        fields = await form(request)
        if not sessions.csrf_ok(s, fields.get("csrf")):
            return refused(403, "CSRF token missing or wrong (reload the page)")
        if sessions.locked_out():
            assert s is not None
            return _headers(HTMLResponse(login_html(s.csrf, "too many failed logins, wait a "
                                                    "minute"), status_code=429))
        new = sessions.login(s, fields.get("secret", ""))
        if new is None:
            assert s is not None
            return _headers(HTMLResponse(login_html(s.csrf, "wrong login secret"),
                                         status_code=403))
        resp = RedirectResponse("/", status_code=303)
        set_cookie(resp, new)
        return _headers(resp)

    async def logout(request: Request) -> Response:
        s = session_of(request)
        if not sessions.csrf_ok(s, (await form(request)).get("csrf")):
            return refused(403, "CSRF token missing or wrong (reload the page)")
        sessions.logout(s)
        resp = RedirectResponse("/login" if sessions.login_required else "/", status_code=303)
        resp.delete_cookie(COOKIE, path="/")
        return _headers(resp)

    async def static(request: Request) -> Response:
        name = request.path_params["name"]
        if name == "console.js":
            return _headers(Response(JS, media_type="text/javascript"))
        if name == "console.css":
            return _headers(Response(CSS, media_type="text/css"))
        return refused(404, "not found")

    async def state(request: Request) -> Response:
        if authed(request) is None:
            return refused(401, "log in first")
        snap = telemetry.snapshot()
        flight, first, path = telemetry.path_since(snap.flight, 0)
        return _headers(JSONResponse({"status": snap.status, "error": snap.error,
                                      "flight": flight, "path_start": first, "path": path}))

    async def library(request: Request) -> Response:
        if authed(request) is None:
            return refused(401, "log in first")
        try:
            items = await run_in_threadpool(client.list)
        except (ControlError, NoReply) as exc:
            return refused(502, str(exc))
        return _headers(JSONResponse({"ok": True, "trajectories": items}))

    async def reference(request: Request) -> Response:
        if authed(request) is None:
            return refused(401, "log in first")
        name = request.path_params["name"]
        ref = await run_in_threadpool(references.get, name) if NAME.fullmatch(name) else None
        if ref is None:
            return refused(404, f"no reference {name!r} in the config's [paths].references")
        return _headers(JSONResponse(ref))

    async def command(request: Request) -> Response:
        cmd = request.path_params["cmd"]
        s = authed(request)
        if s is None:
            return refused(401, "log in first")
        if not sessions.csrf_ok(s, request.headers.get(CSRF_HEADER)):
            return refused(403, "CSRF token missing or wrong (reload the page)")
        if cmd not in COMMANDS:
            return refused(404, f"unknown command {cmd!r}")
        call: Callable[[], dict[str, Any]] = functools.partial(client.request, cmd)
        if cmd == "fly":
            try:
                body = await request.json()
            except ValueError:
                body = None
            name = body.get("name") if isinstance(body, dict) else None
            controller = body.get("controller") if isinstance(body, dict) else None
            if not isinstance(name, str) or not NAME.fullmatch(name):
                return refused(400, "fly needs a trajectory name")
            if controller is not None and controller not in CONTROLLERS:
                return refused(400, f"controller must be one of {', '.join(CONTROLLERS)}")
            call = functools.partial(client.fly, name, controller=controller)
        try:
            result = await run_in_threadpool(call)
        except ControlError as exc:
            return refused(409, exc.reason)
        except NoReply as exc:
            return refused(504, str(exc))
        return _headers(JSONResponse({"ok": True, "cmd": cmd, "result": result}))

    def origin_ok(ws: WebSocket) -> bool:
        origin = ws.headers.get("origin")
        host = ws.headers.get("host", "")
        return origin is None or origin in (f"http://{host}", f"https://{host}")

    async def live(ws: WebSocket) -> None:
        if authed(ws) is None or not origin_ok(ws):
            await ws.close(code=1008)
            return
        await ws.accept()
        flight, sent = -1, 0
        telemetry.viewer(+1)
        try:
            while True:
                snap = telemetry.snapshot()
                flight, first, path = telemetry.path_since(flight, sent)
                sent = first + len(path)
                await ws.send_json({"status": snap.status, "error": snap.error,
                                    "flight": flight, "path_start": first, "path": path})
                await asyncio.sleep(cfg.push)
        except (WebSocketDisconnect, RuntimeError, OSError):  # the page went away
            return
        finally:
            telemetry.viewer(-1)

    @contextlib.asynccontextmanager
    async def lifespan(app: Starlette) -> AsyncIterator[None]:
        telemetry.start()
        try:
            yield
        finally:
            telemetry.stop()

    middleware = []
    if cfg.loopback:
        middleware.append(Middleware(TrustedHostMiddleware,
                                     allowed_hosts=[*LOOPBACK_HOSTS, *cfg.hosts]))
    routes = [
        Route("/", index),
        Route("/login", login_page, methods=["GET"]),
        Route("/login", login, methods=["POST"]),
        Route("/logout", logout, methods=["POST"]),
        Route("/static/{name}", static),
        Route("/api/state", state),
        Route("/api/library", library),
        Route("/api/reference/{name}", reference),
        Route("/api/{cmd}", command, methods=["POST"]),
        WebSocketRoute("/ws", live),
    ]
    return Starlette(routes=routes, middleware=middleware, lifespan=lifespan)


__all__ = ["COMMANDS", "ConsoleSettings", "create_app"]
