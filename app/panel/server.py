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
import ipaddress
import json
import logging
import os
import socket
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from aiohttp import WSMsgType, web

from app.errors import CellError
from app.panel.auth import Sessions, check_password
from app.panel.camera import CameraView
from app.panel.settings import PanelSettings
from app.service.ctlsocket import COMMANDS

log = logging.getLogger("panel")

STATIC = Path(__file__).with_name("static")
COOKIE = "cuttage_session"
PUSH_S = 0.2  # s between status pushes to a client (at most)
SEND_TIMEOUT = 5.0  # s a client may take to take one push before it is dropped
LOGIN_DELAY = 1.0  # s before a wrong password is answered, doubled per failure from that address (to 30 s)
MAX_PUSH_CLIENTS, MAX_VIEWERS = 32, 8  # connections beyond these are refused (503)
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "[::1]")
PUSHER = web.AppKey("pusher", asyncio.Task)
PANEL_COMMANDS = tuple(c for c in COMMANDS if c != "status")
LISTEN_FDS_START = 3  # sd_listen_fds(3)


class PanelError(CellError, RuntimeError):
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
    sessions = Sessions(settings.session_s)
    # Commands wait up to 2 s for the loop, logins ~50 ms of scrypt each: each on threads of their own, logins
    # one at a time, so neither can take the other's threads (nor the cores) from the cell.
    commands_pool = ThreadPoolExecutor(2, thread_name_prefix="panel-cmd")
    login_pool = ThreadPoolExecutor(1, thread_name_prefix="panel-login")
    failures: dict[str, int] = {}
    push = {"text": "", "seq": 0}  # the status as the push sends it, serialised once for every client
    counts = {"push": 0, "view": 0}

    @web.middleware
    async def same_origin(request: web.Request, handler):
        # On the loopback address only this machine's names are ours: another name is a page that rebound its
        # DNS to 127.0.0.1. A state change must come from a page of the panel's own origin.
        host = request.headers.get("Host", "")
        if settings.loopback and host.rsplit(":", 1)[0] not in LOOPBACK_HOSTS:
            return _error(403, f"this panel answers to 127.0.0.1, not {host!r}")
        origin = request.headers.get("Origin")
        if request.method == "POST" and origin is not None and origin not in (f"http://{host}", f"https://{host}"):
            return _error(403, "a command from another site's page is refused")
        return await handler(request)

    app = web.Application(client_max_size=16 * 1024, middlewares=[same_origin])

    def status() -> dict[str, Any]:
        reply = handle({"cmd": "status"})
        return reply.get("status", {}) if reply.get("ok") else {"error": reply.get("error")}

    async def pusher(_: web.Application) -> None:
        while True:
            snap = status()
            snap.pop("age_s", None)
            text = json.dumps(snap)
            if text != push["text"]:
                push["text"], push["seq"] = text, push["seq"] + 1
            await asyncio.sleep(PUSH_S)

    async def start_pusher(a: web.Application) -> None:
        a[PUSHER] = asyncio.ensure_future(pusher(a))

    async def stop(a: web.Application) -> None:
        a[PUSHER].cancel()
        commands_pool.shutdown(wait=False)
        login_pool.shutdown(wait=False)

    app.on_startup.append(start_pusher)
    app.on_cleanup.append(stop)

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
        who = request.remote or "?"
        ok = await asyncio.get_running_loop().run_in_executor(login_pool, check_password, pw, settings.password_hash)
        if not ok:
            failures[who] = n = failures.get(who, 0) + 1
            if len(failures) > 1024:  # a flood of addresses: forget the oldest
                failures.pop(next(iter(failures)))
            await asyncio.sleep(min(30.0, LOGIN_DELAY * 2 ** (n - 1)))
            log.warning("panel: a wrong password from %s (%d in a row)", who, n)
            return _error(401, "wrong password")
        failures.pop(who, None)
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
        reply = await asyncio.get_running_loop().run_in_executor(commands_pool, handle, {"cmd": cmd})
        log.info("panel: %s from %s: %s", cmd, request.remote, "ok" if reply.get("ok") else reply.get("error"))
        return web.json_response(reply, status=200 if reply.get("ok") else 409)

    async def events(request: web.Request) -> web.StreamResponse:
        if counts["push"] >= MAX_PUSH_CLIENTS:
            return _error(503, f"already {MAX_PUSH_CLIENTS} panels connected")
        counts["push"] += 1
        try:
            ws = web.WebSocketResponse(heartbeat=10.0, max_msg_size=4096)
            await ws.prepare(request)
            reader = asyncio.ensure_future(_drain(ws))  # a client sends nothing; its closing ends the push
            sent = -1
            try:
                while not ws.closed and not reader.done():
                    if push["seq"] != sent and push["text"]:
                        seq = push["seq"]
                        try:
                            await asyncio.wait_for(ws.send_str(push["text"]), SEND_TIMEOUT)
                        except (asyncio.TimeoutError, ConnectionError):
                            log.info("panel: a client too slow to take the status (%s): dropped", request.remote)
                            break
                        sent = seq
                    await asyncio.sleep(PUSH_S)
            finally:
                reader.cancel()
                await ws.close()
            return ws
        finally:
            counts["push"] -= 1

    async def camera(request: web.Request) -> web.StreamResponse:
        if view is None:
            return _error(404, "no camera view on this cell")
        if counts["view"] >= MAX_VIEWERS:
            return _error(503, f"already {MAX_VIEWERS} viewers of the camera")
        counts["view"] += 1
        try:
            return await _stream_camera(request, view)
        finally:
            counts["view"] -= 1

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


async def _stream_camera(request: web.Request, view: CameraView) -> web.StreamResponse:
    """The live view as MJPEG (multipart/x-mixed-replace: an <img> shows it, no script, no polling by the page)."""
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
        """sock: a listening socket to serve on (systemd's, inherited_socket()); else it binds settings' own. Who
        may command follows settings.listen, so systemd's socket must listen there too."""
        if sock is not None:
            bound = sock.getsockname()[0]
            if ipaddress.ip_address(bound) != ipaddress.ip_address(settings.listen):
                raise PanelError(f"panel: systemd's socket (cuttage.socket) listens on {bound}, panel.listen says "
                                 f"{settings.listen}: run systemd/install.sh again to write the socket anew")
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
            hint = ("under systemd the panel's socket comes from cuttage.socket: run systemd/install.sh again"
                    if os.environ.get("INVOCATION_ID") else
                    "another service there? set panel.port, or panel.enabled = false")
            self._error = f"panel: cannot listen on {s.listen}:{s.port}: {e.strerror} ({hint})"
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
