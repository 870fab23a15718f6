"""The one source of time for the control loop, and its absolute-deadline schedule.

Times are integer nanoseconds of a monotonic clock (time.perf_counter_ns, CLOCK_MONOTONIC on Linux), so
periods add up exactly and the schedule never drifts.
"""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    def now_ns(self) -> int: ...

    def sleep_until(self, deadline_ns: int) -> None: ...


class MonotonicClock:
    """The real clock. sleep_until sleeps to `spin_ns` before the deadline, then busy-waits the rest.

    The kernel wakes a sleeping thread late by its timer slack and, in Python, by however long another
    thread keeps the GIL; waking early and spinning absorbs both, at the cost of holding one core (and the
    GIL) for spin_ns each cycle.
    """

    def __init__(self, spin_ns: int = 300_000) -> None:
        self.spin_ns = spin_ns

    def now_ns(self) -> int:
        return time.perf_counter_ns()

    def sleep_until(self, deadline_ns: int) -> None:
        remaining = deadline_ns - time.perf_counter_ns()
        if remaining > self.spin_ns:
            time.sleep((remaining - self.spin_ns) * 1e-9)
        while time.perf_counter_ns() < deadline_ns:
            pass


class ManualClock:
    """A clock that moves only when told to: sleeping jumps to the deadline. For deterministic tests."""

    def __init__(self, start_ns: int = 0) -> None:
        self.t = start_ns

    def now_ns(self) -> int:
        return self.t

    def sleep_until(self, deadline_ns: int) -> None:
        self.t = max(self.t, deadline_ns)

    def advance(self, ns: int) -> None:
        self.t += ns


class Ticker:
    """Cycle k is due at start + k·period. A cycle woken a whole period late or more skips the slots it
    missed rather than running them back to back, so the drives never see a burst of setpoints."""

    def __init__(self, clock: Clock, period_ns: int, start_ns: int) -> None:
        if period_ns <= 0:
            raise ValueError(f"period must be positive, got {period_ns} ns")
        self.clock, self.period_ns = clock, period_ns
        self.next_ns = start_ns

    def wait(self) -> tuple[int, int]:
        """Sleep until the next slot: (its scheduled time, slots skipped before it)."""
        now = self.clock.now_ns()
        skipped = 0
        if now >= self.next_ns + self.period_ns:
            skipped = (now - self.next_ns) // self.period_ns
            self.next_ns += skipped * self.period_ns
        self.clock.sleep_until(self.next_ns)
        due = self.next_ns
        self.next_ns += self.period_ns
        return due, skipped

    def started(self, at_ns: int) -> None:
        """The cycle just run sent its SYNC at at_ns. Never early: a cycle woken late (beyond a twentieth of the
        period, the timer's own jitter) moves the schedule, so the next comes a whole period after it rather than
        a short interval later, as the real-time core does."""
        if self.next_ns < at_ns + self.period_ns - self.period_ns // 20:
            self.next_ns = at_ns + self.period_ns
