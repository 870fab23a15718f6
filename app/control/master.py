"""The CANopen master of the six CiA 402 drives and the CiA 401 valve node on one python-can bus.

Two phases, one owner each:
- boot (the caller's thread, before the loop runs): the `canopen` library's SDO client, NMT master and EDS
  reader do the protocol work, with a python-can Notifier feeding them; our code decides the sequence and
  the objects (reset communication, check profiles, configure CSP, PDOs, heartbeats, stop behaviour, start).
- run (the control thread only): our code drains the bus once a cycle and sends the cycle's frames. The
  PDOs are fixed by boot, so they are packed with precompiled structs instead of canopen's PDO objects,
  which decode through the object dictionary on canopen's own thread (too slow and too late for 250 Hz).
"""

from __future__ import annotations

import errno
import logging
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import can
import canopen
from canopen.emcy import EMCY_STRUCT, EmcyError

from app.control import cia402
from app.control.clock import Clock
from app.control.settings import INT32, BusSettings, ControlSettings
from app.errors import CellError

log = logging.getLogger(__name__)

NMT_START, NMT_RESET_COMMUNICATION = 0x01, 0x82
NMT_OPERATIONAL, NMT_BOOTUP = 5, 0
NMT_NAMES = {0: "boot-up", 4: "stopped", 5: "operational", 127: "pre-operational"}
SYNC_ID = 0x080
CAN_ERR_BUSOFF = 0x40  # SocketCAN error-frame class (linux/can/error.h)
IO_PROFILE = 401
MAX_FRAMES_PER_POLL = 256  # a babbling node must not keep the loop draining forever


def frame_bits(dlc: int) -> float:
    """Bits of an 11-bit-ID frame on the wire: 47 of frame and interframe, data bits with ~20 % stuffing."""
    return 47 + 8 * dlc * 1.2


def open_bus(settings: BusSettings) -> can.BusABC:
    """The python-can bus the configuration names: SocketCAN on the Jetson, whose bitrate is the interface's
    (ip link set can0 type can bitrate 1000000), not ours to set."""
    return can.Bus(interface=settings.interface, channel=settings.channel, bitrate=settings.bitrate)


class BootError(CellError, RuntimeError):
    """A node missing, of the wrong profile, or refusing its configuration; says which and why."""


@dataclass(frozen=True)
class Pdo:
    """A PDO as we configure it: the objects it maps (index, subindex, bits) and their packing."""

    entries: tuple[tuple[int, int, int], ...]
    packing: struct.Struct


DRIVE_RPDO = Pdo(((cia402.CONTROLWORD, 0, 16), (cia402.TARGET_POSITION, 0, 32)), struct.Struct("<Hi"))
DRIVE_TPDO = Pdo(((cia402.STATUSWORD, 0, 16), (cia402.POSITION_ACTUAL, 0, 32)), struct.Struct("<Hi"))
IO_OUTPUTS, IO_INPUTS = 0x6200, 0x6000  # CiA 401: 8-bit digital outputs / inputs, sub 1 = first byte
IO_ERROR_MODE, IO_ERROR_VALUE = 0x6206, 0x6207  # per output bit: take the error value on a comm error
IO_RPDO = Pdo(((IO_OUTPUTS, 1, 8),), struct.Struct("<B"))
IO_TPDO = Pdo(((IO_INPUTS, 1, 8),), struct.Struct("<B"))
SYNCHRONOUS, EVENT_DRIVEN = 1, 255  # PDO transmission types: every SYNC / on change (outputs act at once)
COB_INVALID, COB_NO_RTR = 0x8000_0000, 0x4000_0000  # PDO COB-ID bits 31 (not valid) and 30 (no RTR allowed)
ABSENT = (0x0602_0000, 0x0609_0011)  # SDO aborts: no such object, no such sub-index
NMT_GRACE_HEARTBEATS = 2  # node heartbeats after a reset's NMT start before a not-operational one is a fault
MODE_TIMEOUT = 0.5  # s: a drive may show a new mode of operation (0x6061) some ms after the write (0x6060)
QUEUE_FULL = (errno.EAGAIN, errno.EWOULDBLOCK, errno.ENOBUFS)  # a transmit queue full for now, not a bus gone
SEND_RETRY = 50e-6  # s between tries of such a send


@dataclass(frozen=True)
class Emcy:
    node: int
    code: int
    register: int
    description: str


def _u8(v: int) -> bytes:
    return struct.pack("<B", v)


def _u16(v: int) -> bytes:
    return struct.pack("<H", v)


def _u32(v: int) -> bytes:
    return struct.pack("<L", v)


def _i8(v: int) -> bytes:
    return struct.pack("<b", v)


def _i16(v: int) -> bytes:
    return struct.pack("<h", v)


def _i32(v: int) -> bytes:
    return struct.pack("<l", max(-INT32, min(INT32 - 1, v)))


class Master:
    """Boots the nodes, then does the cyclic exchange for the control loop.

    Per-node state the world has (last statusword, position, heartbeat, inputs) lives here, updated by poll();
    everything after boot must be called from the control thread only.
    """

    def __init__(self, bus: can.BusABC, settings: ControlSettings, clock: Clock) -> None:
        self.bus, self.clock = bus, clock
        self.control = settings
        self.settings = s = settings.bus
        valves = settings.valves
        self.io_node = valves.node if valves.backend == "canopen" else None
        self.nodes: tuple[int, ...] = s.nodes + ((self.io_node,) if self.io_node is not None else ())
        n = len(s.nodes)
        self.statusword = [0] * n
        self.position = [0] * n  # counts
        self.feedback_age = [0] * n  # polls since the drive's last TPDO
        self.inputs = 0
        self.inputs_age = 0
        self.nmt_state = dict.fromkeys(self.nodes, NMT_OPERATIONAL)
        self.heartbeat_ns = dict.fromkeys(self.nodes, 0)
        self.nmt_grace_until = 0  # ns: see restart()
        self.emcy: list[Emcy] = []
        self.bus_error: str | None = None
        self.bits = 0.0  # on the wire, sent and received, since the last reset_load()
        self.send_by = 0  # time.monotonic_ns() until which a full transmit queue is tried again (the loop sets it)
        self.tx_busy = 0  # sends a full transmit queue refused for a moment
        self._wall = 0.0  # time.time() at this poll: how long a frame waited, by its stamp
        self._handlers = self._dispatch()
        self._sync = can.Message(arbitration_id=SYNC_ID, data=b"", is_extended_id=False)
        self._heartbeat = can.Message(arbitration_id=0x700 + s.master_node, data=bytes([NMT_OPERATIONAL]),
                                      is_extended_id=False)
        self._sync_task: can.broadcastmanager.CyclicSendTaskABC | None = None

    # ---- boot -------------------------------------------------------------------------------------

    def boot(self) -> None:
        """Reset communication, configure every node, start them; raises BootError naming the node."""
        s = self.settings
        while self.bus.recv(0.0) is not None:  # whatever came before our reset says nothing about it
            pass
        network = canopen.Network(self.bus)
        network.notifier = can.Notifier(self.bus, network.listeners, timeout=0.01)
        try:
            nodes = {}
            for j, node_id in enumerate(s.nodes):
                od = canopen.import_od(s.eds[j], node_id) if s.eds is not None else None
                nodes[node_id] = network.add_node(canopen.RemoteNode(node_id, od))
            if self.io_node is not None:
                nodes[self.io_node] = network.add_node(canopen.RemoteNode(self.io_node, None))
            for node in nodes.values():
                node.sdo.RESPONSE_TIMEOUT = s.sdo_timeout
            self._await_nmt(network, nodes, NMT_RESET_COMMUNICATION, NMT_BOOTUP, "boot-up")
            for j, node_id in enumerate(s.nodes):
                self._configure_drive(nodes[node_id], j)
            if self.io_node is not None:
                self._configure_io(nodes[self.io_node])
            # Where everything is before the first TPDO: the loop's first cycle must not read zeros.
            for j, node_id in enumerate(s.nodes):
                self.statusword[j] = struct.unpack("<H", self._read(nodes[node_id], cia402.STATUSWORD, 0, 2))[0]
                self.position[j] = struct.unpack("<l", self._read(nodes[node_id], cia402.POSITION_ACTUAL, 0, 4))[0]
            if self.io_node is not None:
                self.inputs = self._read(nodes[self.io_node], IO_INPUTS, 1, 1)[0]
            self._await_nmt(network, nodes, NMT_START, NMT_OPERATIONAL, "operational heartbeat")
        finally:
            network.notifier.stop(1.0)
        now = self.clock.now_ns()
        for node_id in self.nodes:
            self.heartbeat_ns[node_id] = now
        log.info("booted: drives %s%s in CSP, SYNC %.1f ms", list(s.nodes),
                 f", I/O node {self.io_node}" if self.io_node is not None else "", s.period * 1e3)

    def _await_nmt(self, network: canopen.Network, nodes: dict, command: int, state: int, what: str) -> None:
        """Broadcast an NMT command and wait until every node's heartbeat has reported `state`."""
        seen: dict[int, set[int]] = {i: set() for i in nodes}
        changed = threading.Condition()

        def watcher(node_id: int) -> Callable[[int], None]:
            def on_state(st: int) -> None:
                with changed:
                    seen[node_id].add(st)
                    changed.notify_all()
            return on_state

        for i in nodes:
            nodes[i].nmt.add_heartbeat_callback(watcher(i))
        network.nmt.send_command(command)
        with changed:
            if not changed.wait_for(lambda: all(state in v for v in seen.values()), self.settings.boot_timeout):
                missing = sorted(i for i, v in seen.items() if state not in v)
                raise BootError(f"no {what} from node(s) {missing} within {self.settings.boot_timeout} s")

    def _write(self, node: canopen.RemoteNode, index: int, sub: int, data: bytes) -> None:
        try:
            node.sdo.download(index, sub, data)
        except (canopen.SdoAbortedError, canopen.SdoCommunicationError) as e:
            raise BootError(f"node {node.id}: writing 0x{index:04X}:{sub}: {e}") from None

    def _present(self, node: canopen.RemoteNode, index: int, sub: int) -> int | None:
        """A 32-bit object's value, or None where the node has no such object (a drive with fewer PDOs)."""
        try:
            data = node.sdo.upload(index, sub)
        except canopen.SdoAbortedError as e:
            if e.code in ABSENT:
                return None
            raise BootError(f"node {node.id}: reading 0x{index:04X}:{sub}: {e}") from None
        except canopen.SdoCommunicationError as e:
            raise BootError(f"node {node.id}: reading 0x{index:04X}:{sub}: {e}") from None
        if len(data) < 4:
            raise BootError(f"node {node.id}: 0x{index:04X}:{sub} has {len(data)} bytes, expected 4")
        return struct.unpack("<L", data[:4])[0]

    def _read(self, node: canopen.RemoteNode, index: int, sub: int, size: int) -> bytes:
        try:
            data = node.sdo.upload(index, sub)
        except (canopen.SdoAbortedError, canopen.SdoCommunicationError) as e:
            raise BootError(f"node {node.id}: reading 0x{index:04X}:{sub}: {e}") from None
        if len(data) < size:
            raise BootError(f"node {node.id}: 0x{index:04X}:{sub} has {len(data)} bytes, expected {size}")
        return data[:size]

    def _check_profile(self, node: canopen.RemoteNode, profile: int) -> None:
        device_type = struct.unpack("<L", self._read(node, 0x1000, 0, 4))[0]
        if device_type & 0xFFFF != profile:
            raise BootError(f"node {node.id}: device profile {device_type & 0xFFFF}, expected CiA {profile}")

    def _heartbeats(self, node: canopen.RemoteNode) -> None:
        s = self.settings
        self._write(node, 0x1017, 0, _u16(round(s.node_heartbeat * 1000)))
        self._write(node, 0x1016, 1, _u32((s.master_node << 16) | round(s.heartbeat_timeout * 1000)))

    def _pdo(self, node: canopen.RemoteNode, comm: int, cob_id: int, pdo: Pdo, transmission: int) -> None:
        """CiA 301's order: invalidate, set type, clear the map, write entries and count, validate. A TPDO's
        bit 30 (RTR) stays as the drive has it: drives refuse a COB-ID that asks them to answer RTRs."""
        mapping = comm + 0x200
        if comm >= 0x1800:
            current = self._present(node, comm, 1)
            if current is None:
                raise BootError(f"node {node.id}: has no PDO 0x{comm:04X}")
            cob_id |= current & COB_NO_RTR
        self._write(node, comm, 1, _u32(cob_id | COB_INVALID))
        self._write(node, comm, 2, _u8(transmission))
        self._write(node, mapping, 0, _u8(0))
        for k, (index, sub, bits) in enumerate(pdo.entries, start=1):
            self._write(node, mapping, k, _u32((index << 16) | (sub << 8) | bits))
        self._write(node, mapping, 0, _u8(len(pdo.entries)))
        self._write(node, comm, 1, _u32(cob_id))

    def _only_pdo1(self, node: canopen.RemoteNode, rpdo: Pdo, tpdo: Pdo, rx_type: int) -> None:
        # Reset communication leaves the device's default PDOs on; any but ours would be load or confusion. A
        # PDO the node does not have is absent, not an error.
        for k in (1, 2, 3):
            for comm in (0x1400 + k, 0x1800 + k):
                current = self._present(node, comm, 1)
                if current is not None and not current & COB_INVALID:
                    self._write(node, comm, 1, _u32(current | COB_INVALID))
        self._pdo(node, 0x1400, 0x200 + node.id, rpdo, rx_type)
        self._pdo(node, 0x1800, 0x180 + node.id, tpdo, SYNCHRONOUS)

    def _check_eds(self, node: canopen.RemoteNode, joint: int) -> None:
        od = node.object_dictionary
        problems = []
        written = [(0x1006, 0, 32), (0x1016, 1, 32), (0x1017, 0, 16), (cia402.ABORT_CONNECTION, 0, 16),
                   (cia402.QUICK_STOP_OPTION, 0, 16), (cia402.MODES_OF_OPERATION, 0, 8),
                   (cia402.QUICK_STOP_DECELERATION, 0, 32), (cia402.FOLLOWING_ERROR_WINDOW, 0, 32),
                   (cia402.SOFTWARE_LIMITS, 1, 32), (cia402.SOFTWARE_LIMITS, 2, 32),
                   (cia402.INTERPOLATION_PERIOD, 1, 8), (cia402.INTERPOLATION_PERIOD, 2, 8)]
        mapped = [*DRIVE_RPDO.entries, *DRIVE_TPDO.entries]
        for index, sub, bits in [*written, *mapped]:
            var = od.get_variable(index, sub)
            if var is None:
                problems.append(f"0x{index:04X}:{sub} missing")
            elif len(var) != bits:
                problems.append(f"0x{index:04X}:{sub} is {len(var)} bits, we use {bits}")
        for index, sub, _ in mapped:
            var = od.get_variable(index, sub)
            if var is not None and not var.pdo_mappable:
                problems.append(f"0x{index:04X}:{sub} not PDO-mappable")
        if problems:
            raise BootError(f"node {node.id}: EDS {self.settings.eds[joint]}: {'; '.join(problems)}")

    def _configure_drive(self, node: canopen.RemoteNode, joint: int) -> None:
        s = self.settings
        if s.eds is not None:
            self._check_eds(node, joint)
        self._check_profile(node, cia402.DEVICE_PROFILE)
        self._only_pdo1(node, DRIVE_RPDO, DRIVE_TPDO, SYNCHRONOUS)
        self._heartbeats(node)
        self._write(node, 0x1006, 0, _u32(round(s.period * 1e6)))
        self._write(node, cia402.INTERPOLATION_PERIOD, 1, _u8(round(s.period * 1e3)))
        self._write(node, cia402.INTERPOLATION_PERIOD, 2, _i8(-3))
        self._write(node, cia402.ABORT_CONNECTION, 0, _i16(cia402.ABORT_QUICK_STOP))
        self._write(node, cia402.QUICK_STOP_OPTION, 0, _i16(cia402.QUICK_STOP_HOLD))
        self._write(node, cia402.MODES_OF_OPERATION, 0, _i8(cia402.MODE_CSP))
        end = time.monotonic() + MODE_TIMEOUT
        while True:  # the display follows the write when the drive has switched, which may take some ms
            mode = struct.unpack("<b", self._read(node, cia402.MODES_DISPLAY, 0, 1))[0]
            if mode == cia402.MODE_CSP:
                break
            if time.monotonic() > end:
                raise BootError(f"node {node.id}: mode {mode} {MODE_TIMEOUT} s after asking for cyclic "
                                "synchronous position (8)")
            time.sleep(0.002)
        self._drive_limits(node, joint)

    def _drive_limits(self, node: canopen.RemoteNode, joint: int) -> None:
        """The drive's own limits, a second line behind ours, written by us so the two cannot disagree."""
        c = self.control
        cpr = self.settings.scale.counts_per_rad[joint]
        scale = self.settings.scale
        lo, hi = scale.to_counts(c.limits.lower)[joint], scale.to_counts(c.limits.upper)[joint]
        self._write(node, cia402.SOFTWARE_LIMITS, 1, _i32(lo))
        self._write(node, cia402.SOFTWARE_LIMITS, 2, _i32(hi))
        self._write(node, cia402.QUICK_STOP_DECELERATION, 0, _u32(round(c.limits.acceleration[joint] * cpr)))
        # Twice ours: the drive's window trips only where our check has failed to.
        self._write(node, cia402.FOLLOWING_ERROR_WINDOW, 0, _u32(round(2 * c.following_error * cpr)))

    def _configure_io(self, node: canopen.RemoteNode) -> None:
        io = self.control.valves.io
        self._check_profile(node, IO_PROFILE)
        self._only_pdo1(node, IO_RPDO, IO_TPDO, EVENT_DRIVEN)
        self._heartbeats(node)
        # On losing us the node takes the error value on these bits by itself: cylinder and belt off. The
        # gripper bit has error mode 0 and keeps its state, so a held cutting is not dropped.
        # Outputs are active high: on = cylinder extended, belt running; the error value 0 is their safe state.
        self._write(node, IO_ERROR_MODE, 1, _u8((1 << io.cylinder) | (1 << io.belt)))
        self._write(node, IO_ERROR_VALUE, 1, _u8(0))

    # ---- run: the control thread only ---------------------------------------------------------------

    def _dispatch(self) -> dict[int, Callable[[can.Message, int], None]]:
        handlers: dict[int, Callable[[can.Message, int], None]] = {}
        for j, node_id in enumerate(self.settings.nodes):
            handlers[0x180 + node_id] = self._tpdo_handler(j)
        for node_id in self.nodes:
            handlers[0x700 + node_id] = self._heartbeat_handler(node_id)
            handlers[0x080 + node_id] = self._emcy_handler(node_id)
        if self.io_node is not None:
            handlers[0x180 + self.io_node] = self._on_inputs
        return handlers

    def _tpdo_handler(self, j: int) -> Callable[[can.Message, int], None]:
        unpack = DRIVE_TPDO.packing.unpack_from
        size = DRIVE_TPDO.packing.size

        def on_tpdo(msg: can.Message, now: int) -> None:
            if len(msg.data) >= size:
                self.statusword[j], self.position[j] = unpack(msg.data)
                self.feedback_age[j] = 0
        return on_tpdo

    def _heartbeat_handler(self, node_id: int) -> Callable[[can.Message, int], None]:
        def on_heartbeat(msg: can.Message, now: int) -> None:
            if msg.data:
                self.nmt_state[node_id] = msg.data[0] & 0x7F
                # At its arrival (the bus's stamp, the kernel's on SocketCAN), not when this poll read it: a
                # heartbeat that waited a period in the socket is a period older.
                waited = self._wall - msg.timestamp if msg.timestamp else 0.0
                self.heartbeat_ns[node_id] = now - round(min(max(waited, 0.0), self.settings.period) * 1e9)
        return on_heartbeat

    def _emcy_handler(self, node_id: int) -> Callable[[can.Message, int], None]:
        def on_emcy(msg: can.Message, now: int) -> None:
            if len(msg.data) == EMCY_STRUCT.size:
                code, register, data = EMCY_STRUCT.unpack(msg.data)
                desc = EmcyError(code, register, data, now * 1e-9).get_desc()
                self.emcy.append(Emcy(node_id, code, register, desc))
        return on_emcy

    def _on_inputs(self, msg: can.Message, now: int) -> None:
        if msg.data:
            self.inputs = msg.data[0]
            self.inputs_age = 0

    def poll(self) -> None:
        """Take every frame that arrived since the last poll into the per-node state."""
        now = self.clock.now_ns()
        self._wall = time.time()
        self.feedback_age = [a + 1 for a in self.feedback_age]
        self.inputs_age += 1
        handlers = self._handlers
        for _ in range(MAX_FRAMES_PER_POLL):
            try:
                msg = self.bus.recv(0.0)
            except can.CanError as e:
                self.bus_error = f"receive failed: {e}"
                return
            if msg is None:
                return
            self.bits += frame_bits(msg.dlc)
            if msg.is_error_frame:
                if msg.arbitration_id & CAN_ERR_BUSOFF:
                    self.bus_error = "bus-off (error frame)"
                continue
            handler = handlers.get(msg.arbitration_id)
            if handler is not None:
                handler(msg, now)

    def _send(self, msg: can.Message) -> bool:
        """A full transmit queue (EAGAIN, ENOBUFS) is counted and tried again until send_by (time.monotonic_ns);
        a frame still refused then, or a real failure, is a bus fault."""
        while True:
            try:
                self.bus.send(msg, timeout=0.0)
            except can.CanError as e:
                if getattr(e, "error_code", None) in QUEUE_FULL:
                    self.tx_busy += 1
                    if time.monotonic_ns() < self.send_by:
                        time.sleep(SEND_RETRY)
                        continue
                    why = ("setpoints not sent within the deadline: the transmit queue stayed full (txqueuelen "
                           "of the interface?)")
                else:
                    why = f"send failed (bus-off?): {e}"
                if self.bus_error is None:
                    self.bus_error = why
                return False
            self.bits += frame_bits(msg.dlc)
            return True

    def restart(self, now: int) -> None:
        """NMT start to every node (one whose communication was reset is pre-operational until told), and
        their heartbeats and feedback counted from now: each node's next frames tell where it is."""
        self._send(can.Message(arbitration_id=0x000, data=bytes([NMT_START, 0]), is_extended_id=False))
        for node_id in self.nodes:
            self.nmt_state[node_id] = NMT_OPERATIONAL
            self.heartbeat_ns[node_id] = now
        self.feedback_age = [0] * len(self.feedback_age)
        self.inputs_age = 0
        # A heartbeat sent before the node took the start may still say pre-operational: not a fault yet.
        self.nmt_grace_until = now + round(NMT_GRACE_HEARTBEATS * self.settings.node_heartbeat * 1e9)

    def send_setpoints(self, controlwords: list[int], targets: list[int]) -> bool:
        """One RPDO per drive: controlword and target position (counts); latched by the drives at SYNC."""
        pack = DRIVE_RPDO.packing.pack
        for node_id, cw, target in zip(self.settings.nodes, controlwords, targets, strict=True):
            target = max(-INT32, min(INT32 - 1, target))
            msg = can.Message(arbitration_id=0x200 + node_id, data=pack(cw, target), is_extended_id=False)
            if not self._send(msg):
                return False
        return True

    def send_sync(self) -> bool:
        return self._send(self._sync)

    def send_heartbeat(self) -> bool:
        return self._send(self._heartbeat)

    def send_outputs(self, byte: int) -> bool:
        assert self.io_node is not None
        return self._send(can.Message(arbitration_id=0x200 + self.io_node, data=IO_RPDO.packing.pack(byte),
                                      is_extended_id=False))

    def start_periodic_sync(self) -> int:
        """SYNC from python-can's send_periodic (the kernel's broadcast manager on SocketCAN); its start time."""
        start = self.clock.now_ns()
        self._sync_task = self.bus.send_periodic(self._sync, self.settings.period)
        return start

    def stop_periodic_sync(self) -> None:
        if self._sync_task is not None:
            self._sync_task.stop()
            self._sync_task = None

    def count_periodic_sync(self) -> None:
        """The kernel's SYNC frames never pass through _send: count one per cycle for the bus load."""
        self.bits += frame_bits(0)

    def reset_load(self) -> None:
        self.bits = 0.0
