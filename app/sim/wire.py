"""The simulated nodes' CAN wire, a socket carrying struct can_frame as a CAN_RAW socket does on the line: the
nodes' end (a cut link, the bus gone off, periodic frames sent from the simulation thread) and the master's
end (stalls injected there, for the Python loop; the real-time core has its own injection)."""

from __future__ import annotations

import socket
from collections.abc import Callable

import can
from can.broadcastmanager import ModifiableCyclicTaskABC

from app.control.clock import Clock
from app.control.fdbus import FdBus

CAN_ERR_BUSOFF = 0x40


class TimedTask(ModifiableCyclicTaskABC):
    """A periodic frame (a node's heartbeat) sent by the simulation thread from its timers, as a device's own
    timer would: not one more Python thread per node contending for the GIL with the control loop."""

    def __init__(self, messages: can.Message | tuple[can.Message, ...], period: float, now: int) -> None:
        super().__init__(messages, period)
        self.next_ns = now
        self.active = True

    def stop(self) -> None:
        self.active = False


class NodeSide:
    """The nodes' end of the wire: frames of a node whose link is cut never leave it; while the bus is off
    (the master's controller off it) the master gets one bus-off error frame and nothing passes either way;
    periodic frames are sent by the simulation thread (service)."""

    def _init_node_side(self, clock: Clock) -> None:
        self.clock = clock
        self.cut: set[int] = set()  # node-IDs
        self.bus_off = False
        self._timed: list[TimedTask] = []

    def go_bus_off(self) -> None:
        self.bus_off = True
        super().send(can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True, dlc=8, data=bytes(8)))

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.bus_off:
            return
        if self.cut and (msg.arbitration_id & 0x7F) in self.cut and msg.arbitration_id > 0x80:
            return
        super().send(msg, timeout)

    def _send_periodic_internal(self, msgs: can.Message | tuple[can.Message, ...], period: float,
                                duration: float | None = None, autostart: bool = True,
                                modifier_callback: Callable[[can.Message], None] | None = None) -> TimedTask:
        task = TimedTask(msgs, period, self.clock.now_ns())
        self._timed.append(task)
        return task

    def service(self, now: int) -> None:
        """Send the periodic frames that are due."""
        self._timed = [t for t in self._timed if t.active]
        for task in self._timed:
            if now >= task.next_ns:
                self.send(task.messages[0])
                task.next_ns = max(task.next_ns + task.period_ns, now)


class NodeFdWire(NodeSide, FdBus):
    """Over a socket carrying struct can_frame, the master in another process. A frame the master is not there
    to take (its receive queue full) is lost, as on a bus, not the end of the nodes' thread."""

    def __init__(self, sock: socket.socket, clock: Clock, kernel_stamps: bool = False) -> None:
        FdBus.__init__(self, sock, channel="sim-drives", kernel_stamps=kernel_stamps)
        self._init_node_side(clock)
        self.lost = 0

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        try:
            super().send(msg, timeout)
        except can.CanOperationError:
            self.lost += 1


class MasterFdWire(FdBus):
    """The master's end: stalls the first frame the loop sends each cycle (the RPDO of `stall_cob`)."""

    def __init__(self, sock: socket.socket, clock: Clock) -> None:
        super().__init__(sock, channel="sim-master")
        self.clock = clock
        self.stall_ns = 0
        self.stall_cob = 0

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.stall_ns and msg.arbitration_id == self.stall_cob:
            self.clock.sleep_until(self.clock.now_ns() + self.stall_ns)
        super().send(msg, timeout)
