"""Simulated servo drives (CiA 402, cyclic synchronous position) and a valve I/O node (CiA 401), speaking real
CANopen frames, with faults to inject: the plant's drives, in the cell's process or one of their own (the rig of
the real control stack on them is app.bench.rig's).

Each node is a `canopen` LocalNode for what the library does well on the slave side (object dictionary
store, SDO server, NMT state, heartbeat producer on its own timer); what a device adds is in
`app.sim.nodes` (PDOs by whatever mapping the master wrote, the 402 power state machine, a position loop
that follows the latched target with a small lag within the drive's software limits, its own quick-stop
ramp (0x6085), the consumer of the master's heartbeat with the 0x6007 / 0x6206 reactions, a SYNC watchdog,
and EMCY), their object dictionaries in `app.sim.od`, the wire in `app.sim.wire`.

One thread runs all the nodes: it takes every frame off the wire and checks the timers between frames. The
wire is a socket pair carrying struct can_frame; the master gets its own end (`master_bus`, or its
descriptor for the real-time core).
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import queue
import socket
import threading
from collections import deque
from collections.abc import Callable, Iterator

import can
import canopen
import numpy as np

from app.control.clock import Clock, ManualClock, MonotonicClock
from app.control.fdbus import FdBus, pair
from app.control.loop import realtime
from app.control.settings import ControlSettings
from app.sim import child
from app.sim.nodes import EMCY_HEARTBEAT, SYNC_WATCHDOG, SimDrive, SimIoNode, SimNode
from app.sim.od import drive_od
from app.sim.wire import MasterFdWire, NodeFdWire

log = logging.getLogger(__name__)

__all__ = ["SYNC_WATCHDOG", "DrivesProcess", "SimulatedDrives", "drive_od", "pumped"]

class SimulatedDrives:
    """Six simulated drives and the I/O node on a fresh socket pair, run by one thread.

    Hand `master_bus` to app.control.master.Master. Fault injections act from the simulation thread at its
    next wake-up; heal() undoes them all (a faulted drive then still needs the master's fault reset).
    """

    def __init__(self, settings: ControlSettings, q0: np.ndarray, clock: Clock, lag: float = 0.002,
                 history: int = 1 << 15, realtime_priority: int = 0, sync_watchdog: float = SYNC_WATCHDOG,
                 wire: socket.socket | None = None, kernel_stamps: bool = False) -> None:
        """clock: the cell's one clock (a ManualClock for lockstep with step()); lag: the position loop's time
        constant (s); realtime_priority: SCHED_FIFO for the simulation thread, so the drives keep time as
        hardware would on a machine whose cores other processes share (0: normal priority); sync_watchdog:
        periods without SYNC before an enabled drive gives the master up; wire: a socket to the master in another
        process (app.control.fdbus), else one end of a fresh socket pair whose other is `master_bus`."""
        self.clock = clock
        self.realtime_priority = realtime_priority
        b = settings.bus
        self.master_bus: MasterFdWire | None = None
        if wire is None:
            ours, wire = pair()
            self.master_bus = MasterFdWire(ours, clock)
        self.wire = NodeFdWire(wire, clock, kernel_stamps)
        self.network = canopen.Network(self.wire)
        counts = b.scale.to_counts(q0)
        # The wrist's drive has two PDOs a direction, as a smaller servo may: the master must not count on four.
        self.drives = [SimDrive(n, self.network, b.master_node, float(c), lag,
                                max_speed=2.0 * settings.limits.velocity[j] * b.scale.counts_per_rad[j],
                                history=history, sync_watchdog=sync_watchdog, pdos=2 if j == 5 else 4)
                       for j, (n, c) in enumerate(zip(b.nodes, counts, strict=True))]
        v = settings.valves
        self.io = SimIoNode(v.node, self.network, b.master_node, v.io.gripper, v.io.gripper_closed,
                            v.io.estop_ok) if v.backend == "canopen" else None
        self.nodes: list[SimNode] = [*self.drives, *([self.io] if self.io is not None else [])]
        self.by_id = {n.id: n for n in self.nodes}
        self.master_node = b.master_node
        # What a bus analyser on the drives' side would show: every SYNC's arrival (the wire's timestamp, the
        # kernel's where the wire has kernel_stamps), and SYNCs before which a drive had no RPDO since the last.
        self.sync_stamps: deque[float] = deque(maxlen=1 << 16)
        self.missed_setpoints = 0
        self._rpdos = frozenset(0x200 + n for n in b.nodes)
        self._fresh: set[int] = set()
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
        if self.wire.bus_off:
            return
        if cob == 0x080:
            if self.sync_stamps and len(self._fresh) < len(self._rpdos):
                self.missed_setpoints += 1
            self.sync_stamps.append(msg.timestamp)
            self._fresh.clear()
        elif cob in self._rpdos:
            self._fresh.add(cob)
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

    def emcy(self, joint: int, code: int = 0x4210, register: int = 0x08) -> None:
        """The drive sends an EMCY (default: temperature, error register: temperature) and stays enabled."""
        self._do(lambda: self.drives[joint].node.emcy.send(code, register))

    def nmt(self, joint: int, command: int) -> None:
        """The drive takes an NMT command of its own (0x80: into pre-operational, as after a glitch)."""
        self._do(lambda: self.drives[joint].on_nmt(command))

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
        """The master's controller goes bus-off: one error frame to it, then nothing passes."""
        self._do(self.wire.go_bus_off)

    def stall_master(self, seconds: float) -> None:
        """Every cycle's first frame (J1's RPDO) leaves `seconds` late: a stalled Python loop or driver."""
        self.master_bus.stall_cob = 0x200 + self.drives[0].id
        self.master_bus.stall_ns = round(seconds * 1e9)

    def press_estop(self) -> None:
        if self.io is None:
            raise RuntimeError("no simulated I/O node: the valves are on GPIO")
        self._do(lambda: setattr(self.io, "estop_pressed", True))

    def heal(self) -> None:
        """Undo every injected fault."""
        if self.master_bus is not None:
            self.master_bus.stall_ns = 0

        def undo() -> None:
            self.wire.bus_off = False
            self.wire.cut.clear()
            for d in self.drives:
                if d.blocked:
                    d.blocked, d.demand = False, d.position  # the jam gone, the loop re-synced to it
                d.clear_fault()
                d.resume_heartbeat()
            if self.io is not None:
                self.io.estop_pressed = False
        self._do(undo)


@contextlib.contextmanager
def pumped(sim: SimulatedDrives, clock: ManualClock) -> Iterator[None]:
    """While the master boots in lockstep (it blocks on SDO answers): the drives pumped from a helper thread,
    a millisecond of cell time a turn."""
    done = threading.Event()

    def pump() -> None:
        while not done.is_set():
            sim.step()
            clock.advance(1_000_000)
            done.wait(0.0001)

    helper = threading.Thread(target=pump, name="sim-boot", daemon=True)
    helper.start()
    try:
        yield
    finally:
        done.set()
        helper.join()


class DrivesProcess:
    """The simulated drives and I/O node in a process of their own, as a line's drives are hardware to the cell:
    `bus` is the master's end of their wire (a socket pair carrying struct can_frame). Fault injections
    (SimulatedDrives' methods), the drives' own records and their view of the SYNCs go over a pipe."""

    def __init__(self, settings: ControlSettings, q0: np.ndarray, realtime_priority: int = 0,
                 sync_watchdog: float = SYNC_WATCHDOG, kernel_stamps: bool = True) -> None:
        ours, theirs = pair()
        ctx = multiprocessing.get_context("spawn")  # never fork a process that holds torch's threads
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_drives_main, daemon=True, name="sim-drives",
                                 args=(settings, q0, theirs, child, realtime_priority, sync_watchdog, kernel_stamps))
        self._proc.start()
        theirs.close()
        child.close()
        try:
            if not self._conn.poll(60.0) or self._conn.recv() != ("ok", "ready"):
                raise RuntimeError("the drives' process did not start")
        except BaseException:
            ours.close()
            self._proc.kill()
            raise
        self.bus = FdBus(ours, channel="sim-drives-process")
        self._closed = False

    def call(self, *request: object, timeout: float = 10.0) -> object:
        self._conn.send(request)
        if not self._conn.poll(timeout):
            raise TimeoutError(f"the drives' process did not answer {request[0]!r} within {timeout:g} s")
        kind, value = self._conn.recv()
        if kind == "error":
            raise RuntimeError(f"the drives' process: {value}")
        return value

    def inject(self, fault: str, *args: object) -> None:
        self.call("inject", fault, args)

    def records(self, since_ns: int) -> list[tuple]:
        """Per drive: DriveRecord.since(since_ns) (times on CLOCK_MONOTONIC, as the cell's clock)."""
        return self.call("records", since_ns)

    def syncs(self) -> tuple[np.ndarray, int]:
        """Every SYNC's arrival (wall-clock s, the kernel's stamp) and the SYNCs that found a drive without
        a fresh RPDO."""
        return self.call("syncs")

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        child.end(self._proc, lambda: self.call("close", timeout=5.0))
        self.bus.shutdown()
        self._conn.close()


def _drives_main(settings: ControlSettings, q0: np.ndarray, wire: socket.socket, conn, priority: int,
                 sync_watchdog: float, kernel_stamps: bool) -> None:
    import logging as logging_
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging_.basicConfig(level=logging_.ERROR)
    drives = SimulatedDrives(settings, q0, MonotonicClock(), realtime_priority=priority, sync_watchdog=sync_watchdog,
                             wire=wire, kernel_stamps=kernel_stamps)
    drives.start()
    conn.send(("ok", "ready"))

    def handle(request: tuple) -> object:
        what = request[0]
        if what == "inject":
            return getattr(drives, request[1])(*request[2])
        if what == "records":
            return [d.log.since(request[1]) for d in drives.drives]
        if what == "syncs":
            return np.array(drives.sync_stamps), drives.missed_setpoints
        raise ValueError(f"unknown request {what!r}")

    try:
        child.serve(conn, handle)
    finally:
        drives.close()
