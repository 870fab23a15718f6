"""What the control loop checks every cycle and how it stops: faults, setpoint validation, the stop ramp."""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from app.control.settings import Limits

# Relative slack on the velocity and acceleration checks: sampling a trajectory planned exactly at its limits
# must pass; anything past the limits by more is refused.
TOLERANCE = 1e-3


class FaultKind(enum.Enum):
    STOP_REQUEST = "stop_request"
    ESTOP = "estop"
    DRIVE_FAULT = "drive_fault"  # a drive in Fault, or out of Operation Enabled when it should be in it
    EMCY = "emcy"
    HEARTBEAT = "heartbeat"  # a node's heartbeat missing or not operational
    FEEDBACK_LOST = "feedback_lost"  # a drive's TPDO (or the I/O node's inputs) missing for too many cycles
    FOLLOWING_ERROR = "following_error"
    MISSED_DEADLINES = "missed_deadlines"
    BUS_OFF = "bus_off"
    INVALID_SETPOINT = "invalid_setpoint"
    ENABLE_TIMEOUT = "enable_timeout"
    HOST_TIMEOUT = "host_timeout"  # the cell (the stream's host) has not called in within control.host_timeout


# Faults that leave us unable to play a ramp in time or at all: the drives stop themselves on their own
# quick-stop ramp (0x6085) at once. Everything else is stopped by our ramp, which keeps the arm on its path.
DRIVE_STOPS = frozenset({FaultKind.MISSED_DEADLINES, FaultKind.BUS_OFF})


@dataclass(frozen=True)
class Fault:
    kind: FaultKind
    message: str
    cycle: int
    time_ns: int

    def __str__(self) -> str:
        return f"{self.kind.value}: {self.message} (cycle {self.cycle})"


class SetpointGuard:
    """Every setpoint before it goes out: inside the joint ranges, a step no larger than v_max·dt, and a
    change of step no larger than a_max·dt² (acceleration), each against the previous two setpoints sent."""

    def __init__(self, limits: Limits, period: float) -> None:
        self.lower, self.upper = limits.lower, limits.upper
        self.max_step = limits.velocity * period * (1 + TOLERANCE)
        self.max_step_change = limits.acceleration * period**2 * (1 + TOLERANCE)

    def check(self, q: np.ndarray, prev: np.ndarray, prev2: np.ndarray) -> str | None:
        """None if q may follow prev (which followed prev2), else why not."""
        if not np.all(np.isfinite(q)):
            return f"not finite: {q.tolist()}"
        out = np.flatnonzero((q < self.lower - 1e-9) | (q > self.upper + 1e-9))
        if out.size:
            j = out[0]
            return f"joint {j + 1} at {q[j]:.4f} rad outside [{self.lower[j]:.4f}, {self.upper[j]:.4f}]"
        step = q - prev
        over = np.flatnonzero(np.abs(step) > self.max_step)
        if over.size:
            j = over[0]
            return f"joint {j + 1} step {abs(step[j]):.5f} rad > {self.max_step[j]:.5f} (v_max·dt)"
        change = step - (prev - prev2)
        over = np.flatnonzero(np.abs(change) > self.max_step_change)
        if over.size:
            j = over[0]
            return (f"joint {j + 1} step change {abs(change[j]):.2e} rad > {self.max_step_change[j]:.2e} "
                    "(a_max·dt²)")
        return None


class StopRamp:
    """A controlled stop from position q moving at v (rad/s): every joint decelerates linearly to rest in the
    same number of cycles, so the arm stays on the line it was moving along, and no joint decelerates
    harder than its a_max."""

    def __init__(self, q: np.ndarray, v: np.ndarray, acceleration: np.ndarray, period: float) -> None:
        t_stop = float(np.max(np.abs(v) / acceleration))
        self.n = math.ceil(t_stop / period - 1e-9)
        self.k = 0
        self.q, self.v0, self.period = q.astype(float), v.astype(float), period

    @property
    def done(self) -> bool:
        return self.k >= self.n

    def next(self) -> np.ndarray:
        """The next setpoint; at rest once done."""
        if self.k < self.n:
            self.k += 1
            self.q = self.q + self.v0 * (1.0 - self.k / self.n) * self.period
        return self.q
