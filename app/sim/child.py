"""The plumbing of a twin part in a process of its own: the child answers requests over a pipe until told to
close (or its parent dies), the parent ends it asked, then killed."""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any


def serve(conn: Any, handle: Callable[[tuple], object]) -> None:
    """Answer ("ok", handle(request)) or ("error", why) for each request until ("close",), the pipe's end or the
    parent's death (the child then no longer has anyone to answer)."""
    parent = os.getppid()
    while True:
        try:
            if not conn.poll(1.0):
                if os.getppid() != parent:
                    return
                continue
            request = conn.recv()
        except EOFError:
            return
        what = request[0]
        if what == "close":
            conn.send(("ok", None))
            return
        try:
            reply = handle(request)
        except Exception as e:  # noqa: BLE001 - the request's failure is the parent's to see, not ours
            conn.send(("error", f"{what}: {e}"))
            continue
        conn.send(("ok", reply))


def end(proc: Any, ask_close: Callable[[], object]) -> None:
    """Ask the child to close, wait 5 s, then kill it; a child that no longer answers is killed."""
    if proc is None or not proc.is_alive():
        return
    try:
        ask_close()
    except (TimeoutError, RuntimeError, OSError, EOFError):
        pass
    proc.join(5.0)
    if proc.is_alive():
        proc.kill()
        proc.join(2.0)
