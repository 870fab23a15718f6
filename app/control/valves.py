"""The cell's three valves and two inputs behind one small interface: a CiA 401 I/O node on the servo bus, or
Jetson GPIO pins. Only the control thread calls apply() and inputs()."""

from __future__ import annotations

import importlib
from dataclasses import dataclass, replace
from typing import Any, Protocol

from app.control.master import Master
from app.control.settings import IoMap


@dataclass(frozen=True)
class ValveOutputs:
    gripper_closed: bool = False
    cylinder_extended: bool = False
    belt_running: bool = False

    def safe(self) -> ValveOutputs:
        """The state a stopped cell keeps: the gripper holds what it holds, the cylinder is retracted (clear of
        the arm) and the belt stands."""
        return replace(self, cylinder_extended=False, belt_running=False)


@dataclass(frozen=True)
class ValveInputs:
    """None where the input is not fitted (or not read yet)."""

    gripper_closed: bool | None = None
    estop_released: bool | None = None


class Valves(Protocol):
    def apply(self, outputs: ValveOutputs, now_ns: int) -> None: ...

    def inputs(self) -> ValveInputs: ...


def _bit(byte: int, bit: int | None) -> bool | None:
    return None if bit is None else bool(byte >> bit & 1)


class CanIoValves:
    """Outputs in the I/O node's RPDO (0x6200), sent on change and every `refresh_ns`; inputs from its TPDO
    (0x6000) as the master received it at the last poll."""

    def __init__(self, master: Master, io: IoMap, refresh_ns: int) -> None:
        self.master, self.io, self.refresh_ns = master, io, refresh_ns
        self._sent: int | None = None
        self._sent_ns = 0

    def _byte(self, o: ValveOutputs) -> int:
        io = self.io
        return (o.gripper_closed << io.gripper) | (o.cylinder_extended << io.cylinder) | (o.belt_running << io.belt)

    def apply(self, outputs: ValveOutputs, now_ns: int) -> None:
        byte = self._byte(outputs)
        if byte != self._sent or now_ns - self._sent_ns >= self.refresh_ns:
            if self.master.send_outputs(byte):
                self._sent, self._sent_ns = byte, now_ns

    def inputs(self) -> ValveInputs:
        if self.master.inputs_age > self.master.control.feedback_timeout:
            return ValveInputs()
        b = self.master.inputs
        return ValveInputs(gripper_closed=_bit(b, self.io.gripper_closed), estop_released=_bit(b, self.io.estop_ok))


class GpioValves:
    """Jetson.GPIO (BOARD numbering): outputs active high, written on change; inputs read each call.

    `gpio` is the Jetson.GPIO module, or anything with its setmode/setup/output/input/cleanup.
    """

    def __init__(self, io: IoMap, gpio: Any | None = None) -> None:
        self.gpio = gpio if gpio is not None else importlib.import_module("Jetson.GPIO")
        self.io = io
        g = self.gpio
        g.setmode(g.BOARD)
        for pin in (io.gripper, io.cylinder, io.belt):
            g.setup(pin, g.OUT, initial=g.LOW)
        for pin in (io.gripper_closed, io.estop_ok):
            if pin is not None:
                g.setup(pin, g.IN)
        self._last: ValveOutputs | None = None

    def apply(self, outputs: ValveOutputs, now_ns: int) -> None:
        if outputs == self._last:
            return
        g, io = self.gpio, self.io
        for pin, on in ((io.gripper, outputs.gripper_closed), (io.cylinder, outputs.cylinder_extended),
                        (io.belt, outputs.belt_running)):
            g.output(pin, g.HIGH if on else g.LOW)
        self._last = outputs

    def inputs(self) -> ValveInputs:
        g, io = self.gpio, self.io

        def read(pin: int | None) -> bool | None:
            return None if pin is None else g.input(pin) == g.HIGH

        return ValveInputs(gripper_closed=read(io.gripper_closed), estop_released=read(io.estop_ok))

    def close(self) -> None:
        self.gpio.cleanup()
