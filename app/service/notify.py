"""The systemd notify protocol (sd_notify(3)): KEY=VALUE lines in one datagram to $NOTIFY_SOCKET.

Written out here rather than taken from a package: it is a dozen lines, and it must handle the abstract
namespace ('@name') that systemd and test harnesses use. Without $NOTIFY_SOCKET (not under systemd) every
call does nothing, so the same process runs from a shell.
"""

from __future__ import annotations

import logging
import os
import socket
import threading

log = logging.getLogger("service")


class Notifier:
    def __init__(self, address: str | None = None) -> None:
        addr = address if address is not None else os.environ.get("NOTIFY_SOCKET", "")
        self.address = addr
        self._sock: socket.socket | None = None
        self._lock = threading.Lock()
        self._warned = False
        if addr:
            if addr.startswith("@"):  # abstract namespace: a leading NUL, no file
                addr = "\0" + addr[1:]
            elif not addr.startswith("/"):
                log.warning("NOTIFY_SOCKET %r is neither a path nor '@name': not notifying systemd", addr)
                return
            self._target = addr
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def send(self, **fields: str) -> bool:
        """One datagram with every field (READY="1", STATUS="…"); False where it could not be sent."""
        if self._sock is None:
            return False
        data = "\n".join(f"{k}={v}" for k, v in fields.items()).encode()
        with self._lock:
            try:
                self._sock.sendto(data, self._target)
            except OSError as e:
                if not self._warned:  # systemd gone or socket full: say so once, the cell goes on
                    log.warning("cannot notify systemd at %s: %s", self.address, e)
                    self._warned = True
                return False
        return True

    def ready(self, status: str) -> bool:
        return self.send(READY="1", STATUS=status, MAINPID=str(os.getpid()))

    def status(self, text: str) -> bool:
        return self.send(STATUS=text)

    def watchdog(self) -> bool:
        return self.send(WATCHDOG="1")

    def stopping(self, status: str) -> bool:
        return self.send(STOPPING="1", STATUS=status)

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def watchdog_interval() -> float | None:
    """The watchdog timeout systemd expects pings within (WatchdogSec=, s), or None where it watches no one
    or another process (WATCHDOG_PID names the one it watches)."""
    usec = os.environ.get("WATCHDOG_USEC", "")
    pid = os.environ.get("WATCHDOG_PID", "")
    if not usec:
        return None
    if pid and pid != str(os.getpid()):
        return None
    try:
        value = int(usec)
    except ValueError:
        log.warning("WATCHDOG_USEC %r is not a number of microseconds: no watchdog pings", usec)
        return None
    return value / 1e6 if value > 0 else None
