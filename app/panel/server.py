"""The panel's HTTP server: the page, the cell's status pushed over a WebSocket, the ctl commands, the live
camera as MJPEG. aiohttp (HTTP, WebSocket and streaming in one well-kept asyncio library with a test client)
runs on a thread of its own with its own event loop; it reads the status the service publishes and hands
commands to the service's own `handle`, so the panel is another way in to the one state machine, never a
second one.

Commands need a session and its CSRF token in the X-CSRF-Token header (a header a cross-site form cannot set).
On the loopback address a session is had for the asking (the operator at the screen); beyond it, only with
the password."""

from __future__ import annotations

import asyncio
import json
import logging
import os
import socket
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from aiohttp import WSMsgType, web

from app.panel.auth import Sessions, check_password
from app.panel.camera import CameraView
from app.panel.settings import PanelSettings
from app.service.ctlsocket import COMMANDS

log = logging.getLogger("panel")

STATIC = Path(__file__).with_name("static")
COOKIE = "cuttage_session"
PUSH_S = 0.2  # s between status pushes to a client (at most)
SEND_TIMEOUT = 5.0  # s a client may take to take one push before it is dropped
LOGIN_DELAY = 1.0  # s before a wrong password is answered
PANEL_COMMANDS = tuple(c for c in COMMANDS if c != "status")
LISTEN_FDS_START = 3  # sd_listen_fds(3)


class PanelError(RuntimeError):
    """The panel could not start (its address taken, say); the message says what to change."""


def inherited_socket() -> socket.socket | None:
    """The panel's listening socket where systemd passed one (cuttage.socket: LISTEN_PID, LISTEN_FDS and
    LISTEN_FDNAMES, sd_listen_fds(3)), else None; taken once, the variables unset so no child inherits them."""
    if os.environ.get("LISTEN_PID") != str(os.getpid()):
        return None
    try:
        n = int(os.environ.get("LISTEN_FDS", "0"))
    except ValueError:
        return None
    names = os.environ.get("LISTEN_FDNAMES", "").split(":")
    for var in ("LISTEN_PID", "LISTEN_FDS", "LISTEN_FDNAMES"):
        os.environ.pop(var, None)
    for i in range(n):
        if n > 1 and (i >= len(names) or names[i] != "panel"):
            continue
        fd = LISTEN_FDS_START + i
        os.set_inheritable(fd, False)
        s = socket.socket(fileno=fd)
        if s.type != socket.SOCK_STREAM or s.family not in (socket.AF_INET, socket.AF_INET6):
            s.detach()
            raise PanelError(f"panel: the socket systemd passed (fd {fd}) is not a TCP socket: check cuttage.socket")
        s.setblocking(False)
        return s
    return None


def build_app(handle: Callable[[dict[str, Any]], dict[str, Any]], settings: PanelSettings,
              view: CameraView | None = None) -> web.Application:
    """The panel as an aiohttp application: `handle` is the service's (app.service.runtime.Service.handle)."""
    app = web.Application(client_max_size=16 * 1024)
    sessions = Sessions(settings.session_s)

    def status() -> dict[str, Any]:
        reply = handle({"cmd": "status"})
        return reply.get("status", {}) if reply.get("ok") else {"error": reply.get("error")}

    def session_of(request: web.Request):
        return sessions.get(request.cookies.get(COOKIE))

    async def index(_: web.Request) -> web.StreamResponse:
        return web.FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-cache"})

    async def get_status(_: web.Request) -> web.Response:
        return web.json_response(status())

    async def get_session(request: web.Request) -> web.Response:
        s = session_of(request)
        resp = web.json_response({"login_required": settings.login_required, "logged_in": s is not None,
                                  "csrf": s.csrf if s else None})
        if s is None and not settings.login_required:  # the screen beside the belt: the operator is there
            token, csrf = sessions.open()
            resp = web.json_response({"login_required": False, "logged_in": True, "csrf": csrf})
            _set_cookie(resp, token, settings)
        return resp

    async def login(request: web.Request) -> web.Response:
        body = await _json_body(request)
        if isinstance(body, web.Response):
            return body
        pw = body.get("password")
        if not isinstance(pw, str) or not pw:
            return _error(400, "send {\"password\": \"...\"}")
        if not settings.password_hash:
            return _error(400, "no login on this panel: it listens on this machine only")
        ok = await asyncio.get_running_loop().run_in_executor(None, check_password, pw, settings.password_hash)
        if not ok:
            await asyncio.sleep(LOGIN_DELAY)
            log.warning("panel: a wrong password from %s", request.remote)
            return _error(401, "wrong password")
        token, csrf = sessions.open()
        log.info("panel: login from %s", request.remote)
        resp = web.json_response({"ok": True, "csrf": csrf})
        _set_cookie(resp, token, settings)
        return resp

    async def logout(request: web.Request) -> web.Response:
        sessions.close(request.cookies.get(COOKIE))
        resp = web.json_response({"ok": True})
        resp.del_cookie(COOKIE, path="/")
        return resp

    async def command(request: web.Request) -> web.Response:
        cmd = request.match_info["cmd"]
        if cmd not in PANEL_COMMANDS:
            return _error(404, f"unknown command {cmd!r}; one of {', '.join(PANEL_COMMANDS)}")
        s = session_of(request)
        if s is None:
            return _error(401, "log in first" if settings.login_required else "no session: reload the page")
        if request.headers.get("X-CSRF-Token") != s.csrf:
            return _error(403, "missing or stale CSRF token: reload the page")
        reply = await asyncio.get_running_loop().run_in_executor(None, handle, {"cmd": cmd})
        log.info("panel: %s from %s: %s", cmd, request.remote, "ok" if reply.get("ok") else reply.get("error"))
        return web.json_response(reply, status=200 if reply.get("ok") else 409)

    async def events(request: web.Request) -> web.WebSocketResponse:
        ws = web.WebSocketResponse(heartbeat=10.0, max_msg_size=4096)
        await ws.prepare(request)
        reader = asyncio.ensure_future(_drain(ws))  # a client sends nothing; its closing ends the push
        last = None
        try:
            while not ws.closed and not reader.done():
                snap = status()
                snap.pop("age_s", None)
                text = json.dumps(snap)
                if text != last:
                    try:
                        await asyncio.wait_for(ws.send_str(text), SEND_TIMEOUT)
                    except (asyncio.TimeoutError, ConnectionError):
                        log.info("panel: a client too slow to take the status (%s): dropped", request.remote)
                        break
                    last = text
                await asyncio.sleep(PUSH_S)
        finally:
            reader.cancel()
            await ws.close()
        return ws

    async def camera(request: web.Request) -> web.StreamResponse:
        if view is None:
            return _error(404, "no camera view on this cell")
        resp = web.StreamResponse(headers={"Content-Type": "multipart/x-mixed-replace; boundary=frame",
                                           "Cache-Control": "no-store"})
        await resp.prepare(request)
        view.watch()
        sent = None
        try:
            while True:
                got = view.latest()
                if got is not None and got[0] != sent:
                    seq, jpeg = got
                    head = f"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: {len(jpeg)}\r\n\r\n".encode()
                    await asyncio.wait_for(resp.write(head + jpeg + b"\r\n"), SEND_TIMEOUT)
                    sent = seq
                await asyncio.sleep(view.period / 2)
        except (asyncio.TimeoutError, ConnectionError, asyncio.CancelledError):
            pass
        finally:
            view.unwatch()
        return resp

    app.router.add_get("/", index)
    app.router.add_static("/static/", STATIC, show_index=False)
    app.router.add_get("/api/status", get_status)
    app.router.add_get("/api/session", get_session)
    app.router.add_post("/api/login", login)
    app.router.add_post("/api/logout", logout)
    app.router.add_post("/api/command/{cmd}", command)
    app.router.add_get("/api/events", events)
    app.router.add_get("/api/camera.mjpg", camera)
    return app


async def _drain(ws: web.WebSocketResponse) -> None:
    async for msg in ws:
        if msg.type in (WSMsgType.CLOSE, WSMsgType.ERROR):
            return


async def _json_body(request: web.Request) -> dict | web.Response:
    try:
        body = await request.json()
    except (ValueError, UnicodeDecodeError):
        return _error(400, "not a JSON body")
    if not isinstance(body, dict):
        return _error(400, "expected a JSON object")
    return body


def _error(status: int, text: str) -> web.Response:
    return web.json_response({"ok": False, "error": text}, status=status)


def _set_cookie(resp: web.Response, token: str, settings: PanelSettings) -> None:
    resp.set_cookie(COOKIE, token, httponly=True, samesite="Strict", path="/", max_age=int(settings.session_s),
                    secure=False)  # plain HTTP on a closed line network; see the README for TLS in front


class PanelServer:
    """The panel served from a thread of its own; `url` once started."""

    def __init__(self, handle: Callable[[dict[str, Any]], dict[str, Any]], settings: PanelSettings,
                 view: CameraView | None = None, sock: socket.socket | None = None) -> None:
        """sock: a listening socket to serve on (systemd's, inherited_socket()); else it binds settings' own."""
        self.handle, self.settings, self.view, self.sock = handle, settings, view, sock
        self.url = ""
        self._loop: asyncio.AbstractEventLoop | None = None
        self._runner: web.AppRunner | None = None
        self._thread: threading.Thread | None = None
        self._started = threading.Event()
        self._error: str | None = None

    def start(self, timeout: float = 10.0) -> None:
        self._thread = threading.Thread(target=self._run, name="panel", daemon=True)
        self._thread.start()
        if not self._started.wait(timeout):
            raise PanelError("panel: the server did not start in time")
        if self._error:
            raise PanelError(self._error)
        log.info("panel at %s (%s%s)", self.url,
                 "commands need a login" if self.settings.login_required else "commands from this machine",
                 "; its socket from systemd" if self.sock is not None else "")

    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _run(self) -> None:
        loop = self._loop = asyncio.new_event_loop()
        asyncio.set_event_loop(loop)
        s = self.settings
        try:
            self._runner = web.AppRunner(build_app(self.handle, s, self.view), access_log=None,
                                         shutdown_timeout=1.0)
            loop.run_until_complete(self._runner.setup())
            if self.sock is not None:
                site = web.SockSite(self._runner, self.sock)
            else:
                site = web.TCPSite(self._runner, s.listen, s.port, reuse_address=True)
            loop.run_until_complete(site.start())
        except OSError as e:
            self._error = (f"panel: cannot listen on {s.listen}:{s.port}: {e.strerror} "
                           "(another service there? set panel.port, or panel.enabled = false)")
            self._started.set()
            return
        host, port = site._server.sockets[0].getsockname()[:2]  # the chosen port, where it is 0
        host = f"[{host}]" if ":" in host else host
        self.url = f"http://{host}:{port}/"
        self._started.set()
        try:
            loop.run_forever()
        finally:
            loop.run_until_complete(self._runner.cleanup())
            loop.close()

    def close(self) -> None:
        if self._loop is not None and self._thread is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(5.0)
        if self.view is not None:
            self.view.close()
