"""The operator's control interface: a local Unix stream socket, one JSON object per line each way.

Request {"cmd": "status"} → {"ok": true, "status": {...}}; a command the cell refuses or does not know →
{"ok": false, "error": "..."}. The socket is the only way in: no network listener. Its mode is 0660 and its
group the configured one, so only that group's members may command the cell.
"""

from __future__ import annotations

import errno
import grp
import json
import logging
import os
import socket
import stat
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from app.errors import CellError

log = logging.getLogger("service")

COMMANDS = ("status", "start", "pause", "resume", "stop", "reset", "tray-replaced")
MAX_LINE = 4096


class CtlError(CellError, RuntimeError):
    """The service cannot be reached or answered badly; the message says why and what to do."""


class SocketPathTaken(CtlError):
    """Something that is not our socket is at the socket's path: a fault of the configuration, not retried."""


class ControlServer:
    """Accepts connections on its own thread; `handle(request) -> reply` runs on each connection's thread."""

    def __init__(self, path: Path, group: str, handle: Callable[[dict[str, Any]], dict[str, Any]]) -> None:
        self.path, self.group, self.handle = Path(path), group, handle
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._closing = threading.Event()
        self._inode: int | None = None

    def start(self) -> None:
        """Bind and listen; a socket file left by a dead process is replaced, a live one is an error."""
        p = self.path
        gid = -1
        if self.group:
            try:
                gid = grp.getgrnam(self.group).gr_gid
            except KeyError:
                raise CtlError(f"control socket: no group {self.group!r} on this machine "
                               f"(service.socket_group; create it or set \"\")") from None
        try:
            mode = os.lstat(p).st_mode
        except FileNotFoundError:
            mode = None
        except OSError as e:
            raise CtlError(f"control socket {p}: cannot look at it: {e.strerror}") from None
        if mode is not None:
            if not stat.S_ISSOCK(mode):
                what = "a directory" if stat.S_ISDIR(mode) else "a link" if stat.S_ISLNK(mode) else "a file"
                raise SocketPathTaken(f"control socket {p}: {what} that is not a socket is there; it is not ours to "
                               "remove: give service.socket (or --socket) a path of its own")
            if _answers(p):
                raise CtlError(f"control socket {p}: another cell service is listening there")
            p.unlink()  # a socket left by a dead service
        try:
            p.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise CtlError(f"control socket: cannot create {p.parent}: {e.strerror}") from None
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        old = os.umask(0o117)  # born 0660: never a moment in which others may connect
        try:
            s.bind(str(p))
        except OSError as e:
            s.close()
            raise CtlError(f"control socket: cannot bind {p}: {e.strerror}") from None
        finally:
            os.umask(old)
        try:
            if gid >= 0:
                os.chown(p, -1, gid)
            os.chmod(p, 0o660)
        except OSError as e:
            s.close()
            raise CtlError(f"control socket {p}: cannot give it to group {self.group!r}: {e.strerror}") from None
        s.listen(8)
        s.settimeout(0.5)
        self._sock = s
        self._inode = os.lstat(p).st_ino  # close() removes this socket, never what someone put there since
        self._thread = threading.Thread(target=self._accept, name="ctl", daemon=True)
        self._thread.start()
        log.info("control socket %s (group %s, mode 0660)", p, self.group or "of the process")

    def alive(self) -> bool:
        """The accept thread runs (the service's health includes it)."""
        return self._thread is not None and self._thread.is_alive()

    def _accept(self) -> None:
        warned = False
        while not self._closing.is_set():
            try:
                conn, _ = self._sock.accept()
            except TimeoutError:
                continue
            except OSError as e:
                if self._closing.is_set() or self._sock is None:
                    return
                if e.errno in (errno.EMFILE, errno.ENFILE, errno.ENOBUFS, errno.ENOMEM):
                    # Out of descriptors for now (a burst of clients): refuse until some close, never for good.
                    if not warned:
                        log.warning("control socket: cannot accept (%s); retrying", e.strerror)
                        warned = True
                    self._closing.wait(0.1)
                    continue
                log.error("control socket: accept failed (%s); retrying", e.strerror)
                self._closing.wait(0.5)
                continue
            warned = False
            try:
                threading.Thread(target=self._serve, args=(conn,), name="ctl-conn", daemon=True).start()
            except RuntimeError:  # no thread to be had: this client is refused, the socket goes on
                conn.close()

    def _serve(self, conn: socket.socket) -> None:
        with conn, conn.makefile("rwb") as f:
            conn.settimeout(30.0)
            try:
                while True:
                    line = f.readline(MAX_LINE + 1)
                    if not line:
                        return
                    if len(line) > MAX_LINE and not line.endswith(b"\n"):
                        while True:  # the whole line is refused: its tail is not a command of its own
                            rest = f.readline(MAX_LINE + 1)
                            if not rest or rest.endswith(b"\n"):
                                break
                    f.write(_encode(self._reply(line)))
                    f.flush()
            except (OSError, ValueError):
                return  # the client went away or stalled: nothing to tell it

    def _reply(self, line: bytes) -> dict[str, Any]:
        if len(line) > MAX_LINE:
            return {"ok": False, "error": f"request longer than {MAX_LINE} bytes"}
        try:
            req = json.loads(line)
        except (ValueError, RecursionError):
            return {"ok": False, "error": "not a JSON line (or nested too deep); send {\"cmd\": \"status\"}"}
        if not isinstance(req, dict) or not isinstance(req.get("cmd"), str):
            return {"ok": False, "error": "expected an object with a string 'cmd'"}
        try:
            return self.handle(req)
        except Exception as e:  # a bug in one command must not take the socket down
            log.exception("control: %s failed", req.get("cmd"))
            return {"ok": False, "error": f"{req['cmd']}: internal error: {e}"}

    def close(self) -> None:
        self._closing.set()
        if self._sock is not None:
            self._sock.close()
            self._sock = None
            try:
                if os.lstat(self.path).st_ino == self._inode:
                    self.path.unlink()
            except FileNotFoundError:
                pass
        if self._thread is not None:
            self._thread.join(2.0)


def _encode(reply: dict[str, Any]) -> bytes:
    try:
        return (json.dumps(reply) + "\n").encode()
    except (TypeError, ValueError) as e:  # a reply that is not JSON is a bug of ours, not the client's
        log.error("control: a reply could not be sent as JSON: %s", e)
        return (json.dumps({"ok": False, "error": f"internal error: reply not JSON ({e})"}) + "\n").encode()


def _answers(path: Path) -> bool:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(1.0)
    try:
        s.connect(str(path))
        return True
    except OSError:
        return False
    finally:
        s.close()


def request(path: Path, cmd: str, timeout: float = 5.0) -> dict[str, Any]:
    """Send one command, return the reply object; CtlError with an operator's message when it cannot."""
    p = Path(path)
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(timeout)
    try:
        try:
            s.connect(str(p))
        except FileNotFoundError:
            raise CtlError(f"the cell service is not running (no socket {p}); "
                           "start it with: systemctl start cuttage") from None
        except ConnectionRefusedError:
            raise CtlError(f"the cell service is not running ({p} is left from an earlier run); "
                           "start it with: systemctl start cuttage") from None
        except PermissionError:
            g = _group_of(p)
            raise CtlError(f"no permission to use {p}: only members of its group '{g}' may command the cell "
                           f"(usermod -aG {g} $USER, then log in again)") from None
        except OSError as e:
            if e.errno == errno.ENOTSOCK or e.errno == errno.ECONNREFUSED:
                raise CtlError(f"{p} is not the cell's control socket") from None
            raise CtlError(f"cannot reach the cell service at {p}: {e.strerror}") from None
        with s.makefile("rwb") as f:
            try:
                f.write((json.dumps({"cmd": cmd}) + "\n").encode())
                f.flush()
                line = f.readline(1 << 20)
            except TimeoutError:
                raise CtlError(f"the cell service did not answer within {timeout:g} s "
                               "(busy or stuck: journalctl -u cuttage)") from None
            except OSError as e:
                raise CtlError(f"the cell service closed the connection: {e.strerror}") from None
    finally:
        s.close()
    if not line:
        raise CtlError("the cell service closed the connection without an answer")
    try:
        reply = json.loads(line)
    except ValueError:
        raise CtlError(f"{p} answered something that is not JSON") from None
    if not isinstance(reply, dict) or "ok" not in reply:
        raise CtlError(f"{p} answered an object without 'ok'")
    return reply


def _group_of(path: Path) -> str:
    try:
        gid = path.stat().st_gid
    except OSError:
        return "?"
    try:
        return grp.getgrgid(gid).gr_name
    except KeyError:
        return str(gid)
