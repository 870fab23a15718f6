"""The tray book: which cell of the current tray holds what, written atomically on every change, so that a
restart or a power cut resumes at the right cell and never sticks twice into one.

A cell is reserved before the arm leaves for it and marked planted (or failed) after; a reservation found
on start means the power went while the arm was on its way or sticking: that cell is marked 'unknown'
and skipped, because sticking a second cutting into a cell that may hold one is worse than an empty cell.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

from app.errors import CellError
from app.files import write_atomic

EMPTY, RESERVED, PLANTED, FAILED, UNKNOWN = "empty", "reserved", "planted", "failed", "unknown"


STATES = frozenset({EMPTY, RESERVED, PLANTED, FAILED, UNKNOWN})


class TrayFull(CellError, RuntimeError):
    """No empty cell is left: the cell waits for tray-replaced."""


class TrayBookError(CellError, ValueError):
    """A tray book that cannot be used as it is (unreadable, or corrupt: not full); says what to do."""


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
        aside = f"move it aside (mv {p} {p}.bad) to start a fresh tray"
        try:
            d = json.loads(p.read_text(encoding="utf-8"))
            state, records, tray_id = list(d["cells"]), list(d["records"]), d["tray_id"]
        except (OSError, ValueError, KeyError, TypeError, RecursionError) as e:
            raise TrayBookError(f"{p}: unreadable tray book ({type(e).__name__}: {e}); {aside}") from None
        if len(state) != cells:
            raise TrayBookError(f"{p}: tray book has {len(state)} cells, the layout {cells}; {aside}")
        bad = next((i for i, s in enumerate(state) if not isinstance(s, str) or s not in STATES), None)
        if bad is not None:
            raise TrayBookError(f"{p}: corrupt tray book: cell {bad} is {state[bad]!r}, not one of "
                                f"{', '.join(sorted(STATES))}; {aside}")
        if len(records) != cells or not all(isinstance(r, dict) for r in records):
            raise TrayBookError(f"{p}: corrupt tray book: {len(records)} records for {cells} cells; {aside}")
        if isinstance(tray_id, bool) or not isinstance(tray_id, int) or tray_id < 1:
            raise TrayBookError(f"{p}: corrupt tray book: tray_id {tray_id!r}; {aside}")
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
        """Written whole or not at all (app.files): a full disk leaves the previous book, and raises."""
        data = {"tray_id": self.tray_id, "cells": self.state, "records": self.records, "saved": time.time()}
        write_atomic(self.path, json.dumps(data))

    def next_empty(self) -> int:
        for i, s in enumerate(self.state):
            if s == EMPTY:
                return i
        raise TrayFull(f"tray {self.tray_id} is full")

    def reserve(self) -> int:
        """The next empty cell, reserved. A book that cannot be written keeps the cell empty (nothing happened
        yet) and raises; finish and release keep what happened in memory, and their next write has it."""
        i = self.next_empty()
        self.state[i] = RESERVED
        try:
            self.save()
        except BaseException:
            self.state[i] = EMPTY
            raise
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
