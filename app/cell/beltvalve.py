"""The belt's valve, the cell's buffer: the belt's timeline (shared with the tracker, which moves tracks by it) is
what the cell commands; the valve follows it to the control period, when a command falls due.

A target planned with a stop has the stop on the timeline (`schedule`); the arm ready for the next cutting runs
the belt (`run`); with no target, a standing belt runs again unless a cutting in the zone that is no target yet
has had less than hold_s to become one (`idle`).
"""

from __future__ import annotations

import logging
from typing import Protocol

from app.perception.belt import BeltTimeline

log = logging.getLogger("cell")


class Valves(Protocol):
    def set_valve(self, name: str, on: bool) -> None: ...


class BeltValve:
    def __init__(self, belt: BeltTimeline, valves: Valves, period: float, hold_s: float) -> None:
        self.belt, self.valves, self.period, self.hold_s = belt, valves, period, hold_s
        self.on = False  # what the valve was last told
        self.stops = 0  # times the cell stopped the belt to hold a target (or to stop)
        self._stood_since: float | None = None  # the belt stands for a cutting that is no target yet

    def run(self, now: float, running: bool) -> None:
        """Run (or stop) the belt from the loop's next cycle on, whatever was scheduled."""
        self.belt.command(now + self.period, running)
        self.due(now)

    def due(self, now: float) -> None:
        """The valve as the timeline says for the loop's next cycle, when its output reaches the I/O node (the
        timeline holds the times the belt's drive gets its commands: a stop scheduled with a target falls due a
        period before)."""
        want = self.belt.commanded(now + 1.5 * self.period)
        if want != self.on:
            self.valves.set_valve("belt", want)
            self.on = want
            self.belt.command(now + self.period, want, final=True)  # when it switches, to the control period
            if want:
                self._stood_since = None
            else:
                self.stops += 1

    def schedule(self, stop: float | None) -> None:
        """The stop a target was planned with, on the timeline: the valve follows when it falls due."""
        if stop is not None:
            self.belt.command(stop, False)

    def idle(self, now: float, waiting: bool) -> None:
        """No target: a standing belt runs again, unless a cutting in the pick zone that is no target yet
        (`waiting`: found again after a miss, still uncertain) has had less than hold_s to become one."""
        if self.belt.commanded(now) or self.belt.scheduled(now):
            self._stood_since = None
            return
        self._stood_since = now if self._stood_since is None else self._stood_since
        if not waiting or now - self._stood_since >= self.hold_s:
            log.info("belt runs: %s", "a cutting in the zone stayed no target" if waiting else "no target in the zone")
            self.run(now, True)

    def halted(self, now: float) -> None:
        """The controlled stop stopped the belt (the loop's safe outputs): the timeline and the valve say so."""
        self.belt.command(now, False, final=True)
        self.on = False
