"""The simulated nodes: a CiA 402 servo drive in cyclic synchronous position mode and a CiA 401 valve I/O node,
each a canopen LocalNode with what a device adds (PDOs by the mapping the master wrote, the 402 state
machine, the position loop, heartbeat consumer reactions, EMCY)."""

from __future__ import annotations

import abc
import logging
import math
import struct
from dataclasses import dataclass

import can
import canopen
import numpy as np
from canopen import objectdictionary as cod
from canopen.sdo import SdoAbortedError

from app.control import cia402
from app.control.cia402 import State
from app.sim.od import drive_od, io_od

log = logging.getLogger(__name__)

ABORT_NOT_MAPPABLE = 0x06040041
ABORT_VALUE_RANGE = 0x06090030
MODE_SWITCH_NS = 5_000_000  # a drive shows a new mode of operation (0x6061) this long after the write (0x6060)
EMCY_HEARTBEAT = 0x8130  # CiA 301: life guard or heartbeat error
EMCY_SYNC_LOST = 0x8100  # communication, generic: no SYNC within SYNC_WATCHDOG periods
SYNC_WATCHDOG = 2  # periods (0x1006) without SYNC before an enabled drive gives the master up
NMT_BOOTUP_CMD, NMT_PREOP_CMD = 0x82, 0x80

_MOVING = (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE, State.FAULT_REACTION)
_STATUSWORD = {  # a statusword for each state (bit 4 voltage enabled, bit 9 remote)
    State.NOT_READY: 0x0000, State.SWITCH_ON_DISABLED: 0x0240, State.READY: 0x0231,
    State.SWITCHED_ON: 0x0233, State.OPERATION_ENABLED: 0x0237, State.QUICK_STOP_ACTIVE: 0x0217,
    State.FAULT_REACTION: 0x021F, State.FAULT: 0x0218,
}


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
        if 0x1800 <= index < 0x1A00 and subindex == 1 and not struct.unpack("<L", data)[0] & 0x4000_0000:
            raise SdoAbortedError(ABORT_VALUE_RANGE)  # a TPDO that would answer RTRs: drives refuse it
        if (0x1600 <= index < 0x1800 or 0x1A00 <= index < 0x1C00) and subindex > 0:
            raw = struct.unpack("<L", data)[0]
            if raw:
                var = self.node.object_dictionary.get_variable(raw >> 16, (raw >> 8) & 0xFF)
                if var is None or not var.pdo_mappable or len(var) != raw & 0xFF:
                    raise SdoAbortedError(ABORT_NOT_MAPPABLE)

    def _mapped(self, comm: int) -> _Mapped | None:
        if comm not in self.node.object_dictionary:
            return None  # a PDO this node does not have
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
                 max_speed: float, history: int, sync_watchdog: float, pdos: int = 4) -> None:
        super().__init__(node_id, drive_od(node_id, pdos), network, master_node)
        self.node.add_read_callback(self._read_live)
        self.node.add_write_callback(self._on_mode_write)
        self.now_ns = 0  # the drive's clock, as of its last timer run
        self._mode_shown, self._mode_from_ns = 0, 0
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
        if index == cia402.MODES_DISPLAY:  # the switch takes some ms (it is made at once, not at NMT start)
            if self.now_ns >= self._mode_from_ns:
                self._mode_shown = self.value(cia402.MODES_OF_OPERATION)
            return self._mode_shown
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

    def _on_mode_write(self, index: int, subindex: int, od: cod.ODVariable, data: bytes) -> None:
        if index == cia402.MODES_OF_OPERATION:
            self._mode_from_ns = self.now_ns + MODE_SWITCH_NS

    def free_run(self, now: int) -> None:
        """The drive's own clock: it gives the master up once sync_watchdog periods pass without SYNC, and
        with SYNC overdue by half a period it steps without one."""
        self.now_ns = now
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
        # The jaws have closed fully, with nothing between them (set by the world: they take their time to close,
        # and a stem between them keeps them from closing fully); the sensor reads closed only then.
        self.jaws_shut = False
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
        if closed is not None and self.outputs >> gripper & 1 and self.jaws_shut:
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
