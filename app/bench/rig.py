"""The rig of the real control stack on the simulated drives, for the tests and the benchmarks: the master booted
on them and the stream [control] rt_core chooses, in real time or in lockstep on a ManualClock. The cell's own
assembly (app.cell.assembly) composes the same parts; this rig holds the stream alone, without a cell.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from app.control.clock import Clock, ManualClock, MonotonicClock
from app.control.loop import Status
from app.control.master import Master
from app.control.settings import ControlSettings
from app.control.stream import SetpointStream, open_stream
from app.sim.drives import SYNC_WATCHDOG, SimulatedDrives, pumped


@dataclass
class SimRig:
    """The real control stack on simulated drives: what tests, benchmarks and the sim cell compose.

    In real time the loop and the drives run on their threads. In lockstep (a ManualClock) nothing runs by
    itself: each step() is one control cycle, the drives' answer to it, and one period of time, so runs are
    deterministic and faster than real time. advance() and wait_for() work in both.
    """

    settings: ControlSettings
    sim: SimulatedDrives
    master: Master
    loop: SetpointStream
    clock: Clock
    lockstep: bool

    def stall_master(self, seconds: float) -> None:
        """Every cycle's frames leave `seconds` late: the stream itself stalled."""
        inject = getattr(self.loop, "inject_stall", None)
        if inject is not None:
            inject(seconds)
        else:
            self.sim.stall_master(seconds)

    def heal(self) -> None:
        self.sim.heal()
        inject = getattr(self.loop, "inject_stall", None)
        if inject is not None:
            inject(0.0)

    def step(self, cycles: int = 1) -> None:
        period = self.loop.period_ns
        for _ in range(cycles):
            self.loop.step()
            self.sim.step()
            self.clock.advance(period)

    def advance(self, seconds: float) -> None:
        """Let `seconds` of cell time pass."""
        if self.lockstep:
            self.step(max(1, round(seconds / self.settings.period)))
        else:
            time.sleep(seconds)

    def wait_for(self, predicate: Callable[[Status], bool], timeout: float) -> Status:
        """The first status for which predicate holds, within `timeout` s of cell time (TimeoutError)."""
        if not self.lockstep:
            return self.loop.wait_for(predicate, timeout)
        for _ in range(max(1, round(timeout / self.settings.period))):
            if predicate(self.loop.status):
                return self.loop.status
            self.step()
        st = self.loop.status
        if predicate(st):
            return st
        raise TimeoutError(f"control: still {st.mode.value} after {timeout} s (fault: {st.fault})")

    def close(self) -> None:
        self.loop.close()
        self.sim.close()


def control_on_sim(settings: ControlSettings, q0: np.ndarray, lockstep: bool = False, lag: float = 0.002,
                   sync_watchdog: float = SYNC_WATCHDOG) -> SimRig:
    """Simulated drives at q0 (rad), the master booted on them, the stream [control] rt_core chooses ready
    (drives disabled): started on its thread in real time, or in lockstep on a ManualClock, driven by
    SimRig.step()."""
    if settings.valves.backend != "canopen":
        raise ValueError("the simulated cell has its valves on a CiA 401 node: valves.backend = \"canopen\"")
    clock: Clock = ManualClock(1_000_000_000) if lockstep else MonotonicClock()
    sim = SimulatedDrives(settings, q0, clock, lag=lag, realtime_priority=0 if lockstep else
                          settings.realtime_priority, sync_watchdog=sync_watchdog)
    try:
        if not lockstep:
            sim.start()
        booting = (lambda: pumped(sim, clock)) if lockstep else contextlib.nullcontext
        master, loop = open_stream(settings, sim.master_bus, clock, booting)
        if not lockstep:
            loop.start()
    except BaseException:
        sim.close()
        raise
    return SimRig(settings, sim, master, loop, clock, lockstep)
