"""The simulated nodes' CAN wire: the nodes' end (a cut link, periodic frames sent from the simulation thread)
on python-can's virtual bus or over a socket to the master in another process, and the master's end on the
virtual bus (bus-off and stalls injected there)."""

from __future__ import annotations

import socket
from collections.abc import Callable

import can
from can.broadcastmanager import ModifiableCyclicTaskABC
from can.interfaces.virtual import VirtualBus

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
    """The nodes' end of the wire: frames of a node whose link is cut never leave it; periodic frames are
    sent by the simulation thread (service)."""

    def _init_node_side(self, clock: Clock) -> None:
        self.clock = clock
        self.cut: set[int] = set()  # node-IDs
        self._timed: list[TimedTask] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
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


class NodeWire(NodeSide, VirtualBus):
    """On python-can's virtual bus, in the cell's process."""

    def __init__(self, channel: str, clock: Clock) -> None:
        VirtualBus.__init__(self, channel=channel)
        self._init_node_side(clock)


class NodeFdWire(NodeSide, FdBus):
    """Over a socket carrying struct can_frame, the master in another process. A frame the master is not there
    to take (its receive queue full) is lost, as on a bus, not the end of the nodes' thread."""

    def __init__(self, sock: socket.socket, clock: Clock) -> None:
        FdBus.__init__(self, sock, channel="sim-drives")
        self._init_node_side(clock)
        self.lost = 0

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        try:
            super().send(msg, timeout)
        except can.CanOperationError:
            self.lost += 1


class MasterWire(VirtualBus):
    """The master's end: goes bus-off (sends raise, one bus-off error frame, nothing received) or stalls the
    first frame the loop sends each cycle (the RPDO of `stall_cob`)."""

    def __init__(self, channel: str, clock: Clock) -> None:
        super().__init__(channel=channel)
        self.clock = clock
        self.bus_off = False
        self._reported = False
        self.stall_ns = 0
        self.stall_cob = 0

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.bus_off:
            raise can.CanOperationError("bus-off (simulated)")
        if self.stall_ns and msg.arbitration_id == self.stall_cob:
            self.clock.sleep_until(self.clock.now_ns() + self.stall_ns)
        super().send(msg, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if not self.bus_off:
            self._reported = False
            return super()._recv_internal(timeout)
        while super()._recv_internal(0.0)[0] is not None:
            pass
        if not self._reported:
            self._reported = True
            return can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True, dlc=8,
                               data=bytes(8)), False
        return None, False
