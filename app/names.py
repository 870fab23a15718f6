"""Names that are also their strings: a state, a phase, a planner compare equal to, hash like, format and
serialise as their value ("idle" == CellState.IDLE), in JSON, logs, the control socket and recordings."""

from __future__ import annotations

import enum


class Named(str, enum.Enum):
    def __str__(self) -> str:
        return self.value

    def __format__(self, spec: str) -> str:
        return format(self.value, spec)

    def __hash__(self) -> int:
        return hash(self.value)
