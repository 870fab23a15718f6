"""Logins for the panel where it listens beyond this machine: a scrypt password hash in the configuration,
random session tokens in a cookie, a CSRF token per session that every command must carry."""

from __future__ import annotations

import hashlib
import hmac
import secrets
import threading
import time
from dataclasses import dataclass

SCRYPT = (2**14, 8, 1)  # n, r, p: about 16 MiB and 50 ms a check on a Jetson's core
MAX_SESSIONS = 64


def hash_password(password: str, salt: bytes | None = None) -> str:
    """The configuration's `panel.password_hash` for a password."""
    n, r, p = SCRYPT
    salt = salt or secrets.token_bytes(16)
    key = hashlib.scrypt(password.encode(), salt=salt, n=n, r=r, p=p, dklen=32)
    return f"scrypt${n}${r}${p}${salt.hex()}${key.hex()}"


def parse_hash(text: str) -> tuple[int, int, int, bytes, bytes]:
    parts = text.split("$")
    if len(parts) != 6 or parts[0] != "scrypt":
        raise ValueError("not of the form scrypt$n$r$p$salt$hash")
    try:
        n, r, p = (int(v) for v in parts[1:4])
        salt, key = bytes.fromhex(parts[4]), bytes.fromhex(parts[5])
    except ValueError:
        raise ValueError("its numbers or hex digits do not parse") from None
    if n < 2 or n & (n - 1) or r < 1 or p < 1 or len(key) < 16 or len(salt) < 8:
        raise ValueError("its parameters are too weak or malformed")
    return n, r, p, salt, key


def check_password(password: str, stored: str) -> bool:
    n, r, p, salt, key = parse_hash(stored)
    got = hashlib.scrypt(password.encode(), salt=salt, n=n, r=r, p=p, dklen=len(key), maxmem=256 * 1024 * 1024)
    return hmac.compare_digest(got, key)


@dataclass
class Session:
    csrf: str
    expires: float


class Sessions:
    """Session token → CSRF token and expiry; any thread."""

    def __init__(self, lifetime_s: float) -> None:
        self.lifetime_s = lifetime_s
        self._s: dict[str, Session] = {}
        self._lock = threading.Lock()

    def open(self) -> tuple[str, str]:
        token, csrf = secrets.token_urlsafe(32), secrets.token_urlsafe(32)
        now = time.monotonic()
        with self._lock:
            self._s = {k: v for k, v in self._s.items() if v.expires > now}
            if len(self._s) >= MAX_SESSIONS:  # the oldest goes: a login never fails for want of room
                del self._s[min(self._s, key=lambda k: self._s[k].expires)]
            self._s[token] = Session(csrf, now + self.lifetime_s)
        return token, csrf

    def get(self, token: str | None) -> Session | None:
        if not token:
            return None
        with self._lock:
            s = self._s.get(token)
            if s is None or s.expires <= time.monotonic():
                self._s.pop(token, None)
                return None
            return s

    def close(self, token: str | None) -> None:
        with self._lock:
            self._s.pop(token or "", None)
