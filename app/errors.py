"""The cell's errors: one root, one family per failure area (libfranka's split), so a caller catches the area it
can answer and a bug (a TypeError, a ValueError from a wrong shape) is never mistaken for one of them.

Each area's family is defined beside what raises it (ConfigError in app.config, ControlError in
app.control.loop, ...) and derives from CellError. The planning family is here, since kinematics (an IK
out of reach) and planning (a path that stalls) both raise it and neither should import the other.
"""

from __future__ import annotations


class CellError(Exception):
    """The root of every error the cell raises on purpose."""


class UsageError(CellError):
    """Bad input from a command line: one line on stderr, exit code 2 (every CLI of the project)."""


class PlanningError(CellError):
    """No motion the cell may stream was found. Not a ValueError: `except ValueError` around bad input never
    takes a cutting out of reach for it, nor it for bad input."""


class Unreachable(PlanningError):
    """The pose is outside the arm's workspace (no branch exists at all)."""


class OutOfLimits(PlanningError):
    """The pose is reachable, but every branch leaves a joint range."""


class Collision(PlanningError):
    """A motion would bring two bodies of the cell into contact: which two, when and where."""

    def __init__(self, a: str, b: str, t: float, q) -> None:
        self.pair, self.t, self.q = (a, b), t, q
        super().__init__(f"{a} would touch {b} at t = {t:.3f} s (q = {[round(float(v), 3) for v in q]})")


class NoPath(PlanningError):
    """The path cannot be timed within the limits (it stalls, overshoots a joint's range, or a planner gives up)."""


class Refused(PlanningError):
    """A target the cell will not go for: outside the pick zone, or where it will be too uncertain."""
