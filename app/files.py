"""Files the cell writes: whole or not at all, and a place checked before the work that fills it.

`write_atomic` writes beside the target, fsyncs, renames over it and fsyncs the folder, so a full disk, a
kill or a power cut leaves the previous file whole (and no temporary behind). `check_writable` says, before
a long run, that its output can be written there at all.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO

from app.errors import CellError


class OutputError(CellError, OSError):
    """An output that cannot be written where it was asked: says where and why in one line."""


@contextlib.contextmanager
def _beside(path: str | Path) -> Iterator[str]:
    """A temporary name beside path; when the block ends without an exception its file, fsync'ed, replaces
    path and the folder is fsync'ed (the rename itself must reach the disk, or a power cut brings the old file
    back); else it is removed."""
    p = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    os.close(fd)
    try:
        yield tmp
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, p)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    dirfd = os.open(p.parent, os.O_RDONLY)
    try:
        os.fsync(dirfd)
    finally:
        os.close(dirfd)


@contextlib.contextmanager
def atomic(path: str | Path, mode: str = "wb") -> Iterator[IO]:
    """A file object whose content replaces path only when the block ends without an exception."""
    with _beside(path) as tmp, open(tmp, mode, **({} if "b" in mode else {"encoding": "utf-8"})) as f:
        yield f


def check_new_folder(path: str | Path, what: str) -> None:
    """OutputError unless path is a folder to be made, or an empty one: never a file written over, never a
    grower's files mixed with ours."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise OutputError(f"{what} {p} is a file; name a folder (it is made)")
    if p.exists() and any(p.iterdir()):
        raise OutputError(f"{what} {p} exists and is not empty; choose a new folder")


def write_atomic(path: str | Path, data: bytes | str) -> None:
    with atomic(path, "wb" if isinstance(data, bytes) else "w") as f:
        f.write(data)


def save_atomic(path: str | Path, write: Callable[[str], None]) -> None:
    """For writers that take a path (torch.save): write(tmp) beside path, then the same rename."""
    with _beside(path) as tmp:
        write(tmp)


def save_figure(path: str | Path, fig) -> None:
    """A matplotlib figure, in the format its name says, written as write_atomic writes."""
    fmt = Path(path).suffix.lstrip(".").lower() or "png"
    save_atomic(path, lambda tmp: fig.savefig(tmp, format=fmt, dpi=110))


def write_image(path: str | Path, image) -> None:
    """An OpenCV image (BGR or grey), encoded as its name says (.png, .jpg), written as write_atomic writes."""
    import cv2

    ok, buf = cv2.imencode(Path(path).suffix or ".png", image)
    if not ok:
        raise OutputError(f"{path}: OpenCV cannot encode an image of this kind; name it .png or .jpg")
    write_atomic(path, buf.tobytes())


def check_writable(path: str | Path, what: str) -> Path:
    """OutputError unless a file can be created at path (its folder exists and is writable, it is not a
    folder itself); checked before the work, so a long run does not end in a lost result."""
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    if p.is_dir():
        raise OutputError(f"{what} {p}: is a folder; name a file")
    if not parent.is_dir():
        raise OutputError(f"{what} {p}: the folder {parent} does not exist; create it first")
    if not os.access(parent, os.W_OK | os.X_OK) or (p.exists() and not os.access(p, os.W_OK)):
        raise OutputError(f"{what} {p}: not writable here; choose a folder you can write")
    return p
