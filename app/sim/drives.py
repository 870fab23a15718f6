"""Simulated servo drives (CiA 402, cyclic synchronous position) and a valve I/O node (CiA 401) on python-can's
virtual bus, speaking real CANopen frames, with faults to inject.

Each node is a `canopen` LocalNode for what the library does well on the slave side (object dictionary
store, SDO server, NMT state, heartbeat producer on its own timer); this module adds what a device does: PDOs
by whatever mapping the master wrote, the 402 power state machine, a position loop that follows the latched
target with a small lag within the drive's software limits, its own quick-stop ramp (0x6085), the consumer of
the master's heartbeat with the 0x6007 / 0x6206 reactions, a SYNC watchdog, and EMCY.

One thread runs all the nodes: it takes every frame off the wire and checks the timers between frames. The
master gets its own end of the wire (`master_bus`), through which bus-off and stalls are injected.
"""

from __future__ import annotations

import abc
import itertools
import logging
import math
import queue
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import can
import canopen
import numpy as np
from can.broadcastmanager import ModifiableCyclicTaskABC
from can.interfaces.virtual import VirtualBus
from canopen import objectdictionary as cod
from canopen.sdo import SdoAbortedError

from app.control import cia402
from app.control.cia402 import State
from app.control.clock import Clock, ManualClock, MonotonicClock
from app.control.fdbus import FdBus
from app.control.loop import ControlLoop, Status, realtime
from app.control.master import Master
from app.control.settings import ControlSettings
from app.control.valves import CanIoValves

log = logging.getLogger(__name__)

_channels = itertools.count()
ABORT_NOT_MAPPABLE = 0x06040041
EMCY_HEARTBEAT = 0x8130  # CiA 301: life guard or heartbeat error
EMCY_SYNC_LOST = 0x8100  # communication, generic: no SYNC within SYNC_WATCHDOG periods
SYNC_WATCHDOG = 2  # periods (0x1006) without SYNC before an enabled drive gives the master up
CAN_ERR_BUSOFF = 0x40
NMT_BOOTUP_CMD, NMT_PREOP_CMD = 0x82, 0x80

_MOVING = (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE, State.FAULT_REACTION)
_STATUSWORD = {  # a statusword for each state (bit 4 voltage enabled, bit 9 remote)
    State.NOT_READY: 0x0000, State.SWITCH_ON_DISABLED: 0x0240, State.READY: 0x0231,
    State.SWITCHED_ON: 0x0233, State.OPERATION_ENABLED: 0x0237, State.QUICK_STOP_ACTIVE: 0x0217,
    State.FAULT_REACTION: 0x021F, State.FAULT: 0x0218,
}


# ---- object dictionaries ------------------------------------------------------------------------------

def _var(name: str, index: int, sub: int, dtype: int, default: int = 0, access: str = "rw",
         mappable: bool = False) -> cod.ODVariable:
    v = cod.ODVariable(name, index, sub)
    v.data_type, v.default, v.access_type, v.pdo_mappable = dtype, default, access, mappable
    return v


def _record(name: str, index: int, members: list[tuple[str, int, int, int, str]]) -> cod.ODRecord:
    rec = cod.ODRecord(name, index)
    for mname, sub, dtype, default, access in members:
        rec.add_member(_var(mname, index, sub, dtype, default, access))
    return rec


def _communication_od(node_id: int, device_type: int, rpdo1: list[int], tpdo1: list[int]) -> cod.ObjectDictionary:
    """What CiA 301 asks of every node, with default PDO 1s (`rpdo1`, `tpdo1`: mapping entries) the master
    must replace: a drive as shipped does not talk CSP."""
    d = cod.ObjectDictionary()
    d.add_object(_var("Device type", 0x1000, 0, cod.UNSIGNED32, device_type, "ro"))
    d.add_object(_var("Error register", 0x1001, 0, cod.UNSIGNED8, 0, "ro"))
    d.add_object(_var("Communication cycle period", 0x1006, 0, cod.UNSIGNED32))
    d.add_object(_record("Consumer heartbeat time", 0x1016, [("Number", 0, cod.UNSIGNED8, 1, "ro"),
                                                              ("Consumer 1", 1, cod.UNSIGNED32, 0, "rw")]))
    d.add_object(_var("Producer heartbeat time", 0x1017, 0, cod.UNSIGNED16))
    for k in range(4):
        for comm, base, default_map in ((0x1400, 0x200, rpdo1), (0x1800, 0x180, tpdo1)):
            cob = base + 0x100 * k + node_id + (0 if k == 0 else 0x8000_0000)
            d.add_object(_record(f"PDO {comm + k:04X} communication", comm + k, [
                ("Highest sub-index", 0, cod.UNSIGNED8, 2, "ro"), ("COB-ID", 1, cod.UNSIGNED32, cob, "rw"),
                ("Transmission type", 2, cod.UNSIGNED8, 255, "rw")]))
            entries = default_map if k == 0 else []
            members = [("Number of entries", 0, cod.UNSIGNED8, len(entries), "rw")]
            members += [(f"Entry {i}", i, cod.UNSIGNED32, entries[i - 1] if i <= len(entries) else 0, "rw")
                        for i in range(1, 9)]
            d.add_object(_record(f"PDO {comm + 0x200 + k:04X} mapping", comm + 0x200 + k, members))
    return d


def drive_od(node_id: int) -> cod.ObjectDictionary:
    """The simulated drive's object dictionary (also exportable as its EDS with canopen.export_od)."""
    d = _communication_od(node_id, 0x0002_0000 | cia402.DEVICE_PROFILE,
                          rpdo1=[0x6040_0010], tpdo1=[0x6041_0010])
    for name, index, dtype, access, mappable in (
            ("Error code", 0x603F, cod.UNSIGNED16, "ro", True),
            ("Abort connection option code", cia402.ABORT_CONNECTION, cod.INTEGER16, "rw", False),
            ("Controlword", cia402.CONTROLWORD, cod.UNSIGNED16, "rw", True),
            ("Statusword", cia402.STATUSWORD, cod.UNSIGNED16, "ro", True),
            ("Quick stop option code", cia402.QUICK_STOP_OPTION, cod.INTEGER16, "rw", False),
            ("Modes of operation", cia402.MODES_OF_OPERATION, cod.INTEGER8, "rw", True),
            ("Modes of operation display", cia402.MODES_DISPLAY, cod.INTEGER8, "ro", True),
            ("Position actual value", cia402.POSITION_ACTUAL, cod.INTEGER32, "ro", True),
            ("Following error window", cia402.FOLLOWING_ERROR_WINDOW, cod.UNSIGNED32, "rw", False),
            ("Target position", cia402.TARGET_POSITION, cod.INTEGER32, "rw", True),
            ("Quick stop deceleration", cia402.QUICK_STOP_DECELERATION, cod.UNSIGNED32, "rw", False)):
        d.add_object(_var(name, index, 0, dtype, 0, access, mappable))
    d.add_object(_record("Software position limit", cia402.SOFTWARE_LIMITS, [
        ("Highest sub-index", 0, cod.UNSIGNED8, 2, "ro"), ("Min position limit", 1, cod.INTEGER32, -(2**31), "rw"),
        ("Max position limit", 2, cod.INTEGER32, 2**31 - 1, "rw")]))
    d.add_object(_record("Interpolation time period", cia402.INTERPOLATION_PERIOD, [
        ("Highest sub-index", 0, cod.UNSIGNED8, 2, "ro"), ("Value", 1, cod.UNSIGNED8, 1, "rw"),
        ("Index", 2, cod.INTEGER8, -3, "rw")]))
    return d


def io_od(node_id: int) -> cod.ObjectDictionary:
    d = _communication_od(node_id, 0x0003_0000 | 401, rpdo1=[0x6200_0108], tpdo1=[0x6000_0108])
    for name, index, access, default in (("Read input 8-bit", 0x6000, "ro", 0), ("Write output 8-bit", 0x6200, "rw", 0),
                                         ("Error mode output 8-bit", 0x6206, "rw", 0xFF),
                                         ("Error value output 8-bit", 0x6207, "rw", 0)):
        rec = cod.ODRecord(name, index)
        rec.add_member(_var("Number", index, 0, cod.UNSIGNED8, 1, "ro"))
        rec.add_member(_var("Byte 1", index, 1, cod.UNSIGNED8, default, access, mappable=index in (0x6000, 0x6200)))
        d.add_object(rec)
    return d


# ---- the wire ---------------------------------------------------------------------------------------

class _TimedTask(ModifiableCyclicTaskABC):
    """A periodic frame (a node's heartbeat) sent by the simulation thread from its timers, as a device's own
    timer would: not one more Python thread per node contending for the GIL with the control loop."""

    def __init__(self, messages: can.Message | tuple[can.Message, ...], period: float, now: int) -> None:
        super().__init__(messages, period)
        self.next_ns = now
        self.active = True

    def stop(self) -> None:
        self.active = False


class _NodeSide:
    """The nodes' end of the wire: frames of a node whose link is cut never leave it; periodic frames are
    sent by the simulation thread (service)."""

    def _init_node_side(self, clock: Clock) -> None:
        self.clock = clock
        self.cut: set[int] = set()  # node-IDs
        self._timed: list[_TimedTask] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.cut and (msg.arbitration_id & 0x7F) in self.cut and msg.arbitration_id > 0x80:
            return
        super().send(msg, timeout)

    def _send_periodic_internal(self, msgs: can.Message | tuple[can.Message, ...], period: float,
                                duration: float | None = None, autostart: bool = True,
                                modifier_callback: Callable[[can.Message], None] | None = None) -> _TimedTask:
        task = _TimedTask(msgs, period, self.clock.now_ns())
        self._timed.append(task)
        return task

    def service(self, now: int) -> None:
        """Send the periodic frames that are due."""
        self._timed = [t for t in self._timed if t.active]
        for task in self._timed:
            if now >= task.next_ns:
                self.send(task.messages[0])
                task.next_ns = max(task.next_ns + task.period_ns, now)


class _NodeWire(_NodeSide, VirtualBus):
    """On python-can's virtual bus, in the cell's process."""

    def __init__(self, channel: str, clock: Clock) -> None:
        VirtualBus.__init__(self, channel=channel)
        self._init_node_side(clock)


class _NodeFdWire(_NodeSide, FdBus):
    """Over a socket carrying struct can_frame, the master in another process."""

    def __init__(self, sock: socket.socket, clock: Clock) -> None:
        FdBus.__init__(self, sock, channel="sim-drives")
        self._init_node_side(clock)


class _MasterWire(VirtualBus):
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


# ---- nodes ------------------------------------------------------------------------------------------

_FORMATS = {cod.UNSIGNED8: "B", cod.INTEGER8: "b", cod.UNSIGNED16: "H", cod.INTEGER16: "h", cod.UNSIGNED32: "L",
            cod.INTEGER32: "l"}


@dataclass(frozen=True)
class _Mapped:
    cob_id: int
    transmission: int
    objects: tuple[tuple[int, int], ...]
    packing: struct.Struct


class SimNode(abc.ABC):
    """The CANopen side every simulated node shares."""

    def __init__(self, node_id: int, dictionary: cod.ObjectDictionary, network: canopen.Network,
                 master_node: int) -> None:
        self.id = node_id
        self.node = canopen.LocalNode(node_id, dictionary)
        network.add_node(self.node)
        self.node.add_write_callback(self._check_mapping)
        self.master_node = master_node
        self.rpdos: list[_Mapped] = []
        self.tpdos: list[_Mapped] = []
        self.master_seen_ns: int | None = None  # consumer armed by the master's first heartbeat
        self.consumer = 0  # 0x1016 sub 1 as of the last NMT start
        self.heartbeat_stopped = False
        self.sync_count = 0

    @property
    def nmt(self) -> str:
        return self.node.nmt.state

    def value(self, index: int, sub: int = 0) -> int:
        var = self.node.object_dictionary.get_variable(index, sub)
        return var.decode_raw(self.node.get_data(index, sub))

    def _check_mapping(self, index: int, subindex: int, od: cod.ODVariable, data: bytes) -> None:
        if (0x1600 <= index < 0x1800 or 0x1A00 <= index < 0x1C00) and subindex > 0:
            raw = struct.unpack("<L", data)[0]
            if raw:
                var = self.node.object_dictionary.get_variable(raw >> 16, (raw >> 8) & 0xFF)
                if var is None or not var.pdo_mappable or len(var) != raw & 0xFF:
                    raise SdoAbortedError(ABORT_NOT_MAPPABLE)

    def _mapped(self, comm: int) -> _Mapped | None:
        cob = self.value(comm, 1)
        if cob & 0x8000_0000:
            return None
        objects, fmt = [], "<"
        for i in range(1, self.value(comm + 0x200, 0) + 1):
            raw = self.value(comm + 0x200, i)
            index, sub = raw >> 16, (raw >> 8) & 0xFF
            objects.append((index, sub))
            fmt += _FORMATS[self.node.object_dictionary.get_variable(index, sub).data_type]
        return _Mapped(cob & 0x7FF, self.value(comm, 2), tuple(objects), struct.Struct(fmt))

    # NMT ---------------------------------------------------------------------------------------------
    def on_nmt(self, command: int) -> None:
        if command in (0x81, 0x82):
            for index in [i for i in self.node.data_store if i < 0x2000 or command == 0x81]:
                del self.node.data_store[index]
            self.master_seen_ns = None
            self.node.nmt.send_command(NMT_BOOTUP_CMD)  # boot-up frame
            self.node.nmt.send_command(NMT_PREOP_CMD)  # and on into pre-operational, heartbeat per 0x1017
        elif command == 0x01:
            # What the master configured in pre-operational holds from here on; read it once.
            self.rpdos = [p for p in (self._mapped(0x1400 + k) for k in range(4)) if p is not None]
            self.tpdos = [p for p in (self._mapped(0x1800 + k) for k in range(4)) if p is not None]
            self.consumer = self.value(0x1016, 1)
            self.node.nmt.send_command(command)
        elif command in (0x02, 0x80):
            self.node.nmt.send_command(command)

    # PDOs ------------------------------------------------------------------------------------------
    def rpdo(self, cob_id: int) -> _Mapped | None:
        for p in self.rpdos:
            if p.cob_id == cob_id:
                return p
        return None

    def on_rpdo(self, pdo: _Mapped, data: bytes) -> None:
        if self.nmt != "OPERATIONAL" or len(data) < pdo.packing.size:
            return
        self.received(dict(zip(pdo.objects, pdo.packing.unpack_from(data), strict=True)), pdo.transmission)

    @abc.abstractmethod
    def received(self, values: dict[tuple[int, int], int], transmission: int) -> None:
        """An RPDO's values (synchronous ones take effect at the next SYNC)."""

    @abc.abstractmethod
    def read(self, index: int, sub: int) -> int:
        """The present value of a mapped object for a TPDO."""

    def send_tpdos(self, bus: can.BusABC) -> None:
        for p in self.tpdos:
            if 1 <= p.transmission <= 240 and self.sync_count % p.transmission == 0:
                data = p.packing.pack(*(self.read(i, s) for i, s in p.objects))
                bus.send(can.Message(arbitration_id=p.cob_id, data=data, is_extended_id=False))

    # heartbeat consumer --------------------------------------------------------------------------------
    def on_master_heartbeat(self, now: int) -> None:
        self.master_seen_ns = now

    def master_lost(self, now: int) -> bool:
        """True once, when the master's heartbeat has been missing longer than 0x1016 allows."""
        consumer = self.consumer
        if self.master_seen_ns is None or consumer >> 16 != self.master_node or not consumer & 0xFFFF:
            return False
        if now - self.master_seen_ns > (consumer & 0xFFFF) * 1_000_000:
            self.master_seen_ns = None  # re-armed by the master's next heartbeat
            return True
        return False

    def stop_heartbeat(self) -> None:
        self.heartbeat_stopped = True
        self.node.nmt.stop_heartbeat()

    def resume_heartbeat(self) -> None:
        if self.heartbeat_stopped:
            self.heartbeat_stopped = False
            self.node.nmt.start_heartbeat(self.value(0x1017))


_STATE_CODES = {st: i for i, st in enumerate(State)}


class DriveRecord:
    """Every step of a drive's position loop in a ring of numpy arrays (no Python object per step, so the
    garbage collector never walks it): time (ns), state, demand and position (counts)."""

    def __init__(self, capacity: int) -> None:
        self.t_ns = np.zeros(capacity, dtype=np.int64)
        self.state = np.zeros(capacity, dtype=np.int8)
        self.demand = np.zeros(capacity)
        self.position = np.zeros(capacity)
        self.count = 0

    def append(self, t_ns: int, state: State, demand: float, position: float) -> None:
        i = self.count % self.t_ns.size
        self.t_ns[i], self.state[i], self.demand[i], self.position[i] = t_ns, _STATE_CODES[state], demand, position
        self.count += 1

    def since(self, t_ns: int) -> tuple[np.ndarray, list[State], np.ndarray, np.ndarray]:
        """The steps from t_ns on, oldest first: times, states, demands, positions."""
        n, cap = self.count, self.t_ns.size
        order = np.arange(n) if n <= cap else np.roll(np.arange(cap), -(n % cap))
        keep = order[self.t_ns[order] >= t_ns]
        states = list(State)
        return self.t_ns[keep], [states[c] for c in self.state[keep]], self.demand[keep], self.position[keep]


class SimDrive(SimNode):
    """A CiA 402 servo in cyclic synchronous position mode."""

    def __init__(self, node_id: int, network: canopen.Network, master_node: int, position: float, lag: float,
                 max_speed: float, history: int, sync_watchdog: float) -> None:
        super().__init__(node_id, drive_od(node_id), network, master_node)
        self.node.add_read_callback(self._read_live)
        self.state = State.SWITCH_ON_DISABLED
        self.position = self.demand = position  # counts
        self.speed = 0.0  # demand velocity, counts/s
        self.lag, self.max_speed, self.sync_watchdog = lag, max_speed, sync_watchdog
        self._cw: int | None = None
        self._target: int | None = None
        self._last_cw = 0
        self.last_sync_ns: int | None = None
        self.last_step_ns: int | None = None
        self.blocked = False
        self.error_code = 0
        self.log = DriveRecord(history)
        self._parameters()

    def on_nmt(self, command: int) -> None:
        super().on_nmt(command)
        if command in (0x81, 0x82):
            self.last_sync_ns = self.last_step_ns = None
        elif command == 0x01:
            self._parameters()

    def _parameters(self) -> None:
        """What the master wrote in pre-operational, read once for the position loop."""
        self.period = (self.value(0x1006) or 4000) * 1e-6
        self.limits = (self.value(cia402.SOFTWARE_LIMITS, 1), self.value(cia402.SOFTWARE_LIMITS, 2))
        self.deceleration = self.value(cia402.QUICK_STOP_DECELERATION)
        self.window = self.value(cia402.FOLLOWING_ERROR_WINDOW)
        self.abort_option = self.value(cia402.ABORT_CONNECTION)
        self.mode = self.value(cia402.MODES_OF_OPERATION)

    def _read_live(self, index: int, subindex: int, od: cod.ODVariable) -> int | None:
        if index == cia402.STATUSWORD:
            return self.statusword
        if index == cia402.POSITION_ACTUAL:
            return round(self.position)
        if index == cia402.MODES_DISPLAY:
            return self.value(cia402.MODES_OF_OPERATION)  # takes effect at once, not at NMT start
        if index == 0x603F:
            return self.error_code
        return None

    @property
    def statusword(self) -> int:
        sw = _STATUSWORD[self.state]
        if self.state is State.OPERATION_ENABLED and abs(self.demand - self.position) > self.window > 0:
            sw |= cia402.SW_FOLLOWING_ERROR
        return sw

    def read(self, index: int, sub: int) -> int:
        if index == cia402.STATUSWORD:
            return self.statusword
        if index == cia402.POSITION_ACTUAL:
            return max(-(2**31), min(2**31 - 1, round(self.position)))
        return self.value(index, sub)

    def received(self, values: dict[tuple[int, int], int], transmission: int) -> None:
        cw = values.get((cia402.CONTROLWORD, 0))
        target = values.get((cia402.TARGET_POSITION, 0))
        if cw is not None:
            self._cw = cw
        if target is not None:
            self._target = target
        if transmission == 255:
            self._apply_command()

    def _apply_command(self) -> bool:
        """Take the received controlword and target; whether a new target was followed."""
        cw, self._cw = self._cw, None
        if cw is not None:
            self._transition(cw)
            self._last_cw = cw
        target, self._target = self._target, None
        if target is None or self.state is not State.OPERATION_ENABLED:
            return False
        lo, hi = self.limits
        step = max(-self.max_speed * self.period, min(self.max_speed * self.period, min(max(target, lo), hi)
                                                      - self.demand))
        self.speed = step / self.period
        self.demand += step
        return True

    def _transition(self, cw: int) -> None:
        st = self.state
        if st is State.FAULT:
            if cw & cia402.CW_FAULT_RESET and not self._last_cw & cia402.CW_FAULT_RESET and not self.error_code:
                self.state = State.SWITCH_ON_DISABLED
            return
        if st in (State.FAULT_REACTION, State.NOT_READY):
            return
        if cw & 0x02 == 0:  # disable voltage
            self.state = State.SWITCH_ON_DISABLED
        elif cw & 0x04 == 0:  # quick stop
            if st is State.OPERATION_ENABLED:
                self.state = State.QUICK_STOP_ACTIVE
            elif st is not State.QUICK_STOP_ACTIVE:
                self.state = State.SWITCH_ON_DISABLED
        elif cw & 0x0F == cia402.CW_SHUTDOWN:
            if st in (State.SWITCH_ON_DISABLED, State.SWITCHED_ON, State.OPERATION_ENABLED):
                self.state = State.READY
        elif cw & 0x0F == cia402.CW_SWITCH_ON:
            if st in (State.READY, State.OPERATION_ENABLED):
                self.state = State.SWITCHED_ON
        elif cw & 0x0F == cia402.CW_ENABLE_OPERATION:
            if st in (State.READY, State.SWITCHED_ON, State.QUICK_STOP_ACTIVE):
                if self.mode == cia402.MODE_CSP:
                    self.state = State.OPERATION_ENABLED
                    self.demand, self.speed = self.position, 0.0

    def _ramp_down(self) -> None:
        """The drive's own stop: decelerate on the quick-stop ramp (0x6085) to rest."""
        dv = self.deceleration * self.period
        self.speed = math.copysign(max(0.0, abs(self.speed) - dv), self.speed) if dv > 0 else 0.0
        self.demand += self.speed * self.period

    def on_sync(self, now: int, bus: can.BusABC) -> None:
        self.last_sync_ns = now
        self.sync_count += 1
        self.send_tpdos(bus)
        self._step(now, self._apply_command())

    def free_run(self, now: int) -> None:
        """The drive's own clock: it gives the master up once sync_watchdog periods pass without SYNC, and
        with SYNC overdue by half a period it steps without one."""
        if (self.state is State.OPERATION_ENABLED and self.last_sync_ns is not None
                and now - self.last_sync_ns > self.sync_watchdog * self.period * 1e9):
            self.lose_master(EMCY_SYNC_LOST)
        if (self.state in _MOVING and self.last_step_ns is not None
                and now - self.last_step_ns >= 1.5 * self.period * 1e9):
            self._step(now, followed=False)
            self.last_step_ns = now - round(0.5 * self.period * 1e9)  # the next one a period on

    def _step(self, now: int, followed: bool) -> None:
        """One period of the position loop. A missing setpoint is extrapolated at the last speed."""
        self.last_step_ns = now
        if self.state is State.OPERATION_ENABLED and not followed:
            lo, hi = self.limits
            ahead = self.demand + self.speed * self.period
            self.demand = min(max(ahead, lo), hi)
            if self.demand != ahead:
                self.speed = 0.0
        elif self.state in (State.QUICK_STOP_ACTIVE, State.FAULT_REACTION):
            self._ramp_down()
            if self.state is State.FAULT_REACTION and self.speed == 0.0:
                self.state = State.FAULT
        elif self.state is not State.OPERATION_ENABLED:
            self.demand, self.speed = self.position, 0.0  # power stage off: the brake holds
        if not self.blocked:
            self.position += (self.demand - self.position) * (1.0 - math.exp(-self.period / self.lag))
        self.log.append(now, self.state, self.demand, self.position)

    def lose_master(self, emcy_code: int) -> None:
        """The master is gone (heartbeat or SYNC): 0x6007 says what to do."""
        option = self.abort_option
        if self.state is not State.OPERATION_ENABLED or option == 0:
            return
        log.warning("sim drive %d: master lost (EMCY 0x%04X), abort connection option %d", self.id, emcy_code,
                    option)
        self.node.emcy.send(emcy_code, 0x11)
        if option == cia402.ABORT_QUICK_STOP:
            self.state = State.QUICK_STOP_ACTIVE
        elif option == 1:
            self.state, self.error_code = State.FAULT_REACTION, emcy_code
        else:
            self.state = State.SWITCH_ON_DISABLED

    def fault(self, code: int, emcy: bool) -> None:
        self.error_code = code
        if self.state in (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE):
            self.state = State.FAULT_REACTION
        else:
            self.state = State.FAULT
        if emcy:
            self.node.emcy.send(code, 0x01)

    def clear_fault(self) -> None:
        if self.error_code:
            self.error_code = 0
            self.node.emcy.reset()


class SimIoNode(SimNode):
    """A CiA 401 node: the output byte drives the valves, the input byte reads the gripper-closed sensor
    (it follows the gripper output) and the e-stop's auxiliary contact."""

    def __init__(self, node_id: int, network: canopen.Network, master_node: int, gripper_bit: int,
                 gripper_closed_bit: int | None, estop_bit: int | None) -> None:
        super().__init__(node_id, io_od(node_id), network, master_node)
        self.node.add_read_callback(self._read_live)
        self.outputs = 0
        self.estop_pressed = False
        # A stem between the jaws keeps them from closing fully: the sensor then reads open. Set by the world.
        self.jaws_blocked = False
        self._bits = (gripper_bit, gripper_closed_bit, estop_bit)

    def _read_live(self, index: int, subindex: int, od: cod.ODVariable) -> int | None:
        if index == 0x6000 and subindex == 1:
            return self.inputs
        if index == 0x6200 and subindex == 1:
            return self.outputs
        return None

    @property
    def inputs(self) -> int:
        gripper, closed, estop = self._bits
        b = 0
        if closed is not None and self.outputs >> gripper & 1 and not self.jaws_blocked:
            b |= 1 << closed
        if estop is not None and not self.estop_pressed:
            b |= 1 << estop
        return b

    def read(self, index: int, sub: int) -> int:
        return self.inputs if (index, sub) == (0x6000, 1) else self.value(index, sub)

    def received(self, values: dict[tuple[int, int], int], transmission: int) -> None:
        if (0x6200, 1) in values:
            self.outputs = values[(0x6200, 1)]

    def on_sync(self, now: int, bus: can.BusABC) -> None:
        self.sync_count += 1
        self.send_tpdos(bus)

    def lose_master(self) -> None:
        """CiA 401 error behaviour: bits with error mode 1 take their error value."""
        mode, value = self.value(0x6206, 1), self.value(0x6207, 1)
        self.outputs = (self.outputs & ~mode) | (value & mode)
        log.warning("sim I/O %d: master lost, outputs to their error values: 0x%02X", self.id, self.outputs)


# ---- the simulated cell ----------------------------------------------------------------------------------

class SimulatedDrives:
    """Six simulated drives and the I/O node on a fresh virtual channel, run by one thread.

    Hand `master_bus` to app.control.master.Master. Fault injections act from the simulation thread at its
    next wake-up; heal() undoes them all (a faulted drive then still needs the master's fault reset).
    """

    def __init__(self, settings: ControlSettings, q0: np.ndarray, clock: Clock, lag: float = 0.002,
                 history: int = 1 << 15, realtime_priority: int = 0, sync_watchdog: float = SYNC_WATCHDOG,
                 wire: socket.socket | None = None) -> None:
        """clock: the cell's one clock (a ManualClock for lockstep with step()); lag: the position loop's time
        constant (s); realtime_priority: SCHED_FIFO for the simulation thread, so the drives keep time as
        hardware would on a machine whose cores other processes share (0: normal priority); sync_watchdog:
        periods without SYNC before an enabled drive gives the master up; wire: a socket to the master in another
        process (app.control.fdbus), else a fresh virtual channel whose master end is `master_bus`."""
        self.clock = clock
        self.realtime_priority = realtime_priority
        b = settings.bus
        self.master_bus: _MasterWire | None = None
        if wire is None:
            channel = f"sim-cell-{next(_channels)}"
            self.master_bus = _MasterWire(channel, clock)
            self.wire: _NodeSide = _NodeWire(channel, clock)
        else:
            self.wire = _NodeFdWire(wire, clock)
        self.network = canopen.Network(self.wire)
        counts = b.scale.to_counts(q0)
        self.drives = [SimDrive(n, self.network, b.master_node, float(c), lag,
                                max_speed=2.0 * settings.limits.velocity[j] * b.scale.counts_per_rad[j],
                                history=history, sync_watchdog=sync_watchdog)
                       for j, (n, c) in enumerate(zip(b.nodes, counts, strict=True))]
        v = settings.valves
        self.io = SimIoNode(v.node, self.network, b.master_node, v.io.gripper, v.io.gripper_closed,
                            v.io.estop_ok) if v.backend == "canopen" else None
        self.nodes: list[SimNode] = [*self.drives, *([self.io] if self.io is not None else [])]
        self.by_id = {n.id: n for n in self.nodes}
        self.master_node = b.master_node
        self._actions: queue.SimpleQueue[Callable[[], None]] = queue.SimpleQueue()
        # Called on the simulation thread after each wake-up's frames: a plant's world answering the outputs.
        self.after_frames: Callable[[], None] | None = None
        self._running = threading.Event()
        self._thread: threading.Thread | None = None
        for n in self.nodes:  # power on
            n.on_nmt(0x81)

    def start(self) -> None:
        self._running.set()
        self._thread = threading.Thread(target=self._run, name="sim-drives", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._running.clear()
        if self._thread is not None:
            self._thread.join(2.0)
        for n in self.nodes:
            n.node.nmt.stop_heartbeat()
        self.wire.shutdown()
        if self.master_bus is not None:
            self.master_bus.shutdown()

    def __enter__(self) -> SimulatedDrives:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # the simulation thread ---------------------------------------------------------------------------
    def _run(self) -> None:
        realtime(self.realtime_priority, "sim drives")
        tick = 0.001  # s: the timers' resolution when the wire is quiet
        while self._running.is_set():
            msg = self.wire.recv(tick)
            self._run_actions()
            self._take(msg)
            if self.after_frames is not None:
                self.after_frames()

    def _run_actions(self) -> None:
        while True:
            try:
                self._actions.get_nowait()()
            except queue.Empty:
                return

    def _take(self, msg: can.Message | None) -> None:
        # Every frame that is waiting before the timers: a thread woken late must not take the wait for a
        # missing SYNC.
        while msg is not None:
            self._on_frame(msg, self.clock.now_ns())
            msg = self.wire.recv(0.0)
        self._timers(self.clock.now_ns())

    def step(self) -> None:
        """Take what is on the wire and run the timers once, in the caller's thread (lockstep, no start())."""
        self._run_actions()
        self._take(self.wire.recv(0.0))

    def _on_frame(self, msg: can.Message, now: int) -> None:
        cob, data = msg.arbitration_id, bytes(msg.data)
        cut = self.wire.cut
        if cob == 0x000 and len(data) == 2:
            for n in self.nodes:
                if data[1] in (0, n.id) and n.id not in cut:
                    n.on_nmt(data[0])
        elif cob == 0x080:
            for n in self.nodes:
                if n.id not in cut and n.nmt == "OPERATIONAL":
                    n.on_sync(now, self.wire)
        elif cob == 0x700 + self.master_node:
            for n in self.nodes:
                if n.id not in cut:
                    n.on_master_heartbeat(now)
        elif 0x600 < cob <= 0x67F:
            node = self.by_id.get(cob - 0x600)
            if node is not None and node.id not in cut and node.nmt != "STOPPED":
                node.node.sdo.on_request(cob, data, now * 1e-9)
        elif 0x200 <= cob < 0x580:
            node = self.by_id.get(cob & 0x7F)
            if node is not None and node.id not in cut:
                pdo = node.rpdo(cob)
                if pdo is not None:
                    node.on_rpdo(pdo, data)

    def _timers(self, now: int) -> None:
        self.wire.service(now)
        for d in self.drives:
            if d.master_lost(now):
                d.lose_master(EMCY_HEARTBEAT)
            d.free_run(now)
        if self.io is not None and self.io.master_lost(now):
            self.io.lose_master()

    # fault injection (any thread) ---------------------------------------------------------------------
    def _do(self, action: Callable[[], None]) -> None:
        self._actions.put(action)

    def drive_fault(self, joint: int, code: int = 0x2310, emcy: bool = True) -> None:
        """Drive of `joint` (0-based) faults (default: overcurrent); with or without its EMCY."""
        self._do(lambda: self.drives[joint].fault(code, emcy))

    def emcy(self, joint: int, code: int = 0x4210) -> None:
        """The drive sends an EMCY (default: temperature) and stays enabled."""
        self._do(lambda: self.drives[joint].node.emcy.send(code, 0x08))

    def stop_heartbeat(self, joint: int) -> None:
        self._do(self.drives[joint].stop_heartbeat)

    def lose_link(self, joint: int) -> None:
        """The drive's connector comes loose: it neither receives nor sends."""
        self._do(lambda: self.wire.cut.add(self.drives[joint].id))

    def lose_io_link(self) -> None:
        """The I/O node's connector comes loose."""
        if self.io is None:
            raise RuntimeError("no simulated I/O node: the valves are on GPIO")
        self._do(lambda: self.wire.cut.add(self.io.id))

    def block(self, joint: int) -> None:
        """The joint jams: its position stops following the demand."""
        self._do(lambda: setattr(self.drives[joint], "blocked", True))

    def bus_off(self) -> None:
        self.master_bus.bus_off = True

    def stall_master(self, seconds: float) -> None:
        """Every cycle's first frame (J1's RPDO) leaves `seconds` late: a stalled loop or driver."""
        self.master_bus.stall_cob = 0x200 + self.drives[0].id
        self.master_bus.stall_ns = round(seconds * 1e9)

    def press_estop(self) -> None:
        if self.io is None:
            raise RuntimeError("no simulated I/O node: the valves are on GPIO")
        self._do(lambda: setattr(self.io, "estop_pressed", True))

    def heal(self) -> None:
        """Undo every injected fault."""
        if self.master_bus is not None:
            self.master_bus.bus_off = False
            self.master_bus.stall_ns = 0

        def undo() -> None:
            self.wire.cut.clear()
            for d in self.drives:
                if d.blocked:
                    d.blocked, d.demand = False, d.position  # the jam gone, the loop re-synced to it
                d.clear_fault()
                d.resume_heartbeat()
            if self.io is not None:
                self.io.estop_pressed = False
        self._do(undo)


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
    valves: CanIoValves
    loop: ControlLoop
    clock: Clock
    lockstep: bool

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
    """Simulated drives at q0 (rad), the master booted on them, the control loop ready (drives disabled):
    started on its thread in real time, or in lockstep on a ManualClock, driven by SimRig.step()."""
    if settings.valves.backend != "canopen":
        raise ValueError("the simulated cell has its valves on a CiA 401 node: valves.backend = \"canopen\"")
    clock: Clock = ManualClock(1_000_000_000) if lockstep else MonotonicClock()
    sim = SimulatedDrives(settings, q0, clock, lag=lag, realtime_priority=0 if lockstep else
                          settings.realtime_priority, sync_watchdog=sync_watchdog)
    master = Master(sim.master_bus, settings, clock)
    try:
        if lockstep:
            _boot_in_sim_time(master, sim, clock)
        else:
            sim.start()
            master.boot()
        valves = CanIoValves(master, settings.valves.io, round(settings.valves.refresh * 1e9))
        loop = ControlLoop(settings, master, valves, clock)
        if not lockstep:
            loop.start()
    except BaseException:
        sim.close()
        raise
    return SimRig(settings, sim, master, valves, loop, clock, lockstep)


def _boot_in_sim_time(master: Master, sim: SimulatedDrives, clock: ManualClock) -> None:
    """Boot blocks on SDO answers: pump the drives from a helper thread, a millisecond of cell time a turn."""
    done = threading.Event()

    def pump() -> None:
        while not done.is_set():
            sim.step()
            clock.advance(1_000_000)
            done.wait(0.0001)

    helper = threading.Thread(target=pump, name="sim-boot", daemon=True)
    helper.start()
    try:
        master.boot()
    finally:
        done.set()
        helper.join()
