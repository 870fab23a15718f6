"""The setpoint stream opened on a bus: the master booted, and the loop that streams (the real-time core, or the
Python loop where the core cannot run), for the cell's assembly and the rig of the tests alike.

`SetpointStream` is the one contract both keep (ros2_control's hardware interface: the cyclic side only reads,
updates and writes; everything here is a command to it or a read of its status), so the cell, the twin and the
benches hold either by this type alone."""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable
from typing import Protocol

import can

from app.control import rtcore
from app.control.clock import Clock
from app.control.loop import ControlLoop, CycleTiming, Status
from app.control.master import Master
from app.control.settings import ControlSettings
from app.control.valves import CanIoValves, GpioValves, ValveOutputs
from app.planning.trajectory import JointTrajectory

log = logging.getLogger(__name__)


class SetpointStream(Protocol):
    """What the cell asks of the setpoint stream, the same on the real-time core and the Python loop."""

    rt_core: str  # "c" or "python": which one this is
    period: float  # s between SYNCs
    period_ns: int
    periodic_sync: bool  # SYNC from the kernel's broadcast manager rather than the stream
    timing: CycleTiming | rtcore.CoreTiming  # per-cycle due, start and end times

    def start(self) -> None:
        """The cyclic thread started (the master booted); the drives stay disabled until enable()."""

    def enable(self) -> None:
        """Every drive towards Operation Enabled, then hold where the arm is."""

    def play(self, trajectory: JointTrajectory) -> None:
        """Play from its t = 0 at the next cycle, in place of what plays or was handed in before (ControlError
        where the mode takes no motion)."""

    def set_valves(self, outputs: ValveOutputs) -> None:
        """The outputs from the next cycle (refused, and logged, while a fault is latched)."""

    def request_stop(self, reason: str = "stop requested") -> None:
        """The controlled stop and a latched fault with `reason` as its cause."""

    def reset(self) -> None:
        """NMT start to every node, the latched fault cleared, re-enabled (a cause still there latches again)."""

    def host_alive(self) -> None:
        """The cell's call-in, once a step: its silence past control.host_timeout is a fault."""

    def disable(self) -> None:
        """The arm to rest and every drive disabled, whatever latches meanwhile."""

    def undisabled(self) -> tuple[int, ...]:
        """Joints (1-based) whose drives have not confirmed that they are disabled."""

    @property
    def status(self) -> Status:
        """The latest cycle's status (any thread)."""

    @property
    def running(self) -> bool:
        """The cyclic thread is started and not yet closed."""

    @property
    def died(self) -> BaseException | None:
        """Why the cyclic thread ended while the cell counted on it, or None."""

    def step(self) -> None:
        """One cycle now, in the caller's thread (lockstep on a ManualClock, never beside start())."""

    def wait_for(self, predicate: Callable[[Status], bool], timeout: float) -> Status:
        """The first status for which predicate holds (TimeoutError with the last after timeout s)."""

    def close(self, timeout: float = 3.0) -> tuple[int, ...]:
        """disable(), the thread ended: the joints whose drives did not confirm within timeout s."""



def open_stream(settings: ControlSettings, bus: can.BusABC, clock: Clock,
                booting: Callable[[], contextlib.AbstractContextManager] = contextlib.nullcontext,
                gpio: object | None = None) -> tuple[Master, SetpointStream]:
    """Boot the master on `bus` (inside `booting()`) and make the loop [control] rt_core chooses; not started.

    Raises BootError (app.control.master) for a node that does not boot, ControlError where rt_core = "c"
    cannot run. With the core, the master's frames pass through it (one owner of the descriptor)."""
    kind = rtcore.choose(settings, bus)
    core = rtcore.Core(settings, rtcore.fd_of(bus)) if kind == "c" else None
    master = Master(core.bus if core is not None else bus, settings, clock)
    try:
        with booting():
            master.boot()
        if core is not None:
            return master, rtcore.CoreLoop(settings, master, core, clock)
        if settings.valves.backend == "canopen":
            valves = CanIoValves(master, settings.valves.io, round(settings.valves.refresh * 1e9))
        else:
            valves = GpioValves(settings.valves.io, gpio)
        return master, ControlLoop(settings, master, valves, clock)
    except BaseException:
        if core is not None:
            core.close()
        raise
