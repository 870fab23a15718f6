"""The planning error family: every way the cell can fail to find a motion it may stream. The cycle catches
PlanningError (a target refused, a transfer tried otherwise), never a bare ValueError, so a bug (bad input,
a wrong shape) is not mistaken for a cutting out of reach. Each is still a ValueError for callers that take
any bad value (the CLI's one line)."""

from __future__ import annotations


class PlanningError(ValueError):
    """No motion the cell may stream was found."""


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
