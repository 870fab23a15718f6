"""The setpoint stream opened on a bus: the master booted, and the loop that streams (the real-time core, or the
Python loop where the core cannot run), for the cell's assembly and the rig of the tests alike."""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable
from typing import Union

import can

from app.control import rtcore
from app.control.clock import Clock
from app.control.loop import ControlLoop
from app.control.master import Master
from app.control.settings import ControlSettings
from app.control.valves import CanIoValves, GpioValves

log = logging.getLogger(__name__)

Loop = Union[ControlLoop, rtcore.CoreLoop]  # noqa: UP007 (a runtime alias on Python 3.10)


def open_stream(settings: ControlSettings, bus: can.BusABC, clock: Clock,
                booting: Callable[[], contextlib.AbstractContextManager] = contextlib.nullcontext,
                gpio: object | None = None) -> tuple[Master, Loop]:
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
