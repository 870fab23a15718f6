"""The tray book: which cell of the current tray holds what, written atomically on every change, so that a
restart or a power cut resumes at the right cell and never sticks twice into one.

A cell is reserved before the arm leaves for it and marked planted (or failed) after; a reservation found
on start means the power went while the arm was on its way or sticking: that cell is marked 'unknown'
and skipped, because sticking a second cutting into a cell that may hold one is worse than an empty cell.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

EMPTY, RESERVED, PLANTED, FAILED, UNKNOWN = "empty", "reserved", "planted", "failed", "unknown"


class TrayFull(RuntimeError):
    """No empty cell is left: the cell waits for tray-replaced."""


@dataclass
class TrayBook:
    path: Path
    cells: int
    tray_id: int = 1
    state: list[str] | None = None
    records: list[dict] | None = None

    def __post_init__(self) -> None:
        self.path = Path(self.path)
        if self.state is None:
            self.state = [EMPTY] * self.cells
        if self.records is None:
            self.records = [{} for _ in range(self.cells)]

    @classmethod
    def open(cls, path: str | Path, cells: int) -> TrayBook:
        """The book at path, or a new one for a fresh tray; a reservation left by a crash becomes 'unknown'."""
        p = Path(path)
        if not p.exists():
            book = cls(p, cells)
            book.save()
            return book
        try:
            d = json.loads(p.read_text(encoding="utf-8"))
            state, records, tray_id = list(d["cells"]), list(d["records"]), int(d["tray_id"])
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise ValueError(f"{p}: unreadable tray book ({e}); move it aside to start a fresh tray") from None
        if len(state) != cells:
            raise ValueError(f"{p}: tray book has {len(state)} cells, the layout {cells}")
        book = cls(p, cells, tray_id, state, records)
        changed = False
        for i, s in enumerate(book.state):
            if s == RESERVED:
                book.state[i] = UNKNOWN
                book.records[i] = {**book.records[i], "outcome": UNKNOWN, "note": "reserved when the cell stopped"}
                changed = True
        if changed:
            book.save()
        return book

    def save(self) -> None:
        data = {"tray_id": self.tray_id, "cells": self.state, "records": self.records, "saved": time.time()}
        tmp = self.path.with_name(self.path.name + ".tmp")
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(data, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)
        # The rename itself must reach the disk too, or a power cut can bring the old book back.
        dirfd = os.open(self.path.parent, os.O_RDONLY)
        try:
            os.fsync(dirfd)
        finally:
            os.close(dirfd)

    def next_empty(self) -> int:
        for i, s in enumerate(self.state):
            if s == EMPTY:
                return i
        raise TrayFull(f"tray {self.tray_id} is full")

    def reserve(self) -> int:
        i = self.next_empty()
        self.state[i] = RESERVED
        self.save()
        return i

    def finish(self, cell: int, planted: bool, record: dict) -> None:
        if self.state[cell] != RESERVED:
            raise ValueError(f"cell {cell} is {self.state[cell]}, not reserved")
        self.state[cell] = PLANTED if planted else FAILED
        self.records[cell] = record
        self.save()

    def release(self, cell: int) -> None:
        """Give a reserved cell back (the cutting was missed before the arm went to the tray)."""
        if self.state[cell] == RESERVED:
            self.state[cell] = EMPTY
            self.save()

    def replace_tray(self) -> None:
        self.tray_id += 1
        self.state = [EMPTY] * self.cells
        self.records = [{} for _ in range(self.cells)]
        self.save()

    @property
    def full(self) -> bool:
        return EMPTY not in self.state

    def count(self, what: str) -> int:
        return sum(s == what for s in self.state)
