"""The setpoint stream in native code: the real-time core (`_rtcore.c`) behind the control loop's interface.

The core owns the CAN descriptor (a CAN_RAW socket on the line, one end of a socket pair in the twin) and runs
the cyclic exchange on its own thread: SYNC, RPDOs, heartbeat and valve outputs out; TPDOs, heartbeats, EMCY
and error frames in; every check of app.control.loop and the stop ramp, each period, without the GIL. Python
talks to it through ctypes, which releases the GIL for every call:

- `CoreBus`, a python-can bus whose frames pass through the core (SDO and NMT for canopen's boot), so one
  owner holds the socket;
- `CoreLoop`, the control loop's interface (enable, play, set_valves, request_stop, reset, status,
  wait_for, close), which hands the core trajectories as setpoint buffers sampled at the period ahead of
  time, and reads its status snapshot.

Where the library is not built (no compiler) or is of another version of the source, `why_not()` says so and
the cell runs the Python loop.
"""

from __future__ import annotations

import ctypes
import logging
import os
import socket
import threading
import time
import weakref
from collections.abc import Callable

import can
import numpy as np
from canopen.emcy import EmcyError

from app.build import RTCORE, load_kernel
from app.control import cia402
from app.control.clock import Clock
from app.control.fdbus import CAN_EFF_FLAG, CAN_ERR_FLAG, CAN_RTR_FLAG
from app.control.loop import ControlError, Mode, Status, last_sample, report_disable, wait_for
from app.control.master import NMT_GRACE_HEARTBEATS, NMT_START, Master
from app.control.settings import ControlSettings
from app.control.supervisor import Fault, FaultKind
from app.control.valves import ValveInputs, ValveOutputs
from app.planning.trajectory import JointTrajectory

log = logging.getLogger(__name__)

LIBRARY = RTCORE.target()
MAXJ, MAXWARN = 8, 32
CORE_PRIORITY = 80  # SCHED_FIFO of the core where [control] realtime_priority leaves it 0: it works µs a period
MAX_SECONDS = 60.0  # the longest trajectory one play() may hand the core
PASS_PER_CYCLE = 8  # pass-through frames (SDO, NMT) the core sends a cycle at most, after its own (_rtcore.c)
# The C enums by the names the core gives them (rt_mode_name, rt_fault_name, rt_play_name), read at load.
MODES: tuple[Mode, ...] = ()
KINDS: tuple[FaultKind | None, ...] = ()
PLAY_ANSWERS: tuple[str, ...] = ()

_i32, _i64, _f64 = ctypes.c_int32, ctypes.c_int64, ctypes.c_double


class RtConfig(ctypes.Structure):
    _fields_ = [("n", _i32), ("nodes", _i32 * MAXJ), ("io_node", _i32), ("master_node", _i32),
                ("counts_per_rad", _f64 * MAXJ), ("offset_counts", _f64 * MAXJ),
                ("lower", _f64 * MAXJ), ("upper", _f64 * MAXJ), ("velocity", _f64 * MAXJ),
                ("acceleration", _f64 * MAXJ), ("following_error", _f64),
                ("period_ns", _i64), ("deadline_ns", _i64), ("heartbeat_timeout_ns", _i64),
                ("enable_timeout_ns", _i64), ("refresh_ns", _i64), ("nmt_grace_ns", _i64),
                ("heartbeat_every", _i32), ("feedback_timeout", _i32), ("max_missed", _i32),
                ("missed_window", _i32), ("send_sync", _i32), ("priority", _i32), ("safe_clear", _i32),
                ("io_estop_bit", _i32), ("n_warnings", _i32), ("warnings", _i32 * MAXWARN), ("capacity", _i32),
                ("host_timeout_ns", _i64)]


class RtStatus(ctypes.Structure):
    _fields_ = [("mode", _i32), ("fault_kind", _i32), ("also", _i32), ("died", _i32), ("fault_cycle", _i64),
                ("fault_time_ns", _i64), ("cycle", _i64), ("missed", _i64), ("count", _i64), ("tx_busy", _i64),
                ("q_command", _f64 * MAXJ), ("q_actual", _f64 * MAXJ), ("statusword", _i32 * MAXJ),
                ("feedback_age", _i32 * MAXJ), ("outputs", _i32), ("inputs", _i32), ("inputs_age", _i32),
                ("mem_locked", _i32), ("bits", _f64), ("fault_msg", ctypes.c_char * 256)]


class RtEmcy(ctypes.Structure):
    _fields_ = [("node", _i32), ("code", _i32), ("reg", _i32), ("latched", _i32)]


class RtFrame(ctypes.Structure):
    _fields_ = [("id", ctypes.c_uint32), ("dlc", ctypes.c_uint8), ("pad", ctypes.c_uint8 * 3),
                ("data", ctypes.c_uint8 * 8)]


_lib: ctypes.CDLL | None = None
_why: str | None = None
_loaded = False


def _names(fn: Callable[[int], bytes | None]) -> list[str]:
    out, i = [], 0
    while (name := fn(i)) is not None:
        out.append(name.decode())
        i += 1
    return out


def _load() -> None:
    global _lib, _why, _loaded, MODES, KINDS, PLAY_ANSWERS
    _loaded = True
    lib, _why = load_kernel(RTCORE)
    if lib is None:
        return
    if lib.rt_sizeof_config() != ctypes.sizeof(RtConfig) or lib.rt_sizeof_status() != ctypes.sizeof(RtStatus):
        _why = f"{LIBRARY.name}: its structures differ from app/control/rtcore.py's"
        return
    for fn in (lib.rt_mode_name, lib.rt_fault_name, lib.rt_play_name):
        fn.argtypes, fn.restype = [ctypes.c_int], ctypes.c_char_p
    try:
        MODES = tuple(Mode(n) for n in _names(lib.rt_mode_name))
        KINDS = tuple(FaultKind(n) if n else None for n in _names(lib.rt_fault_name))
    except ValueError as e:
        _why = f"{LIBRARY.name} names a mode or fault app/control does not know: {e}"
        return
    PLAY_ANSWERS = tuple(_names(lib.rt_play_name))
    p = ctypes.c_void_p
    lib.rt_create.restype = p
    lib.rt_create.argtypes = [ctypes.POINTER(RtConfig), ctypes.c_int]
    for name, args, res in (
            ("rt_seed", [p, ctypes.POINTER(_i32), ctypes.POINTER(_i32), _i32, _i64], None),
            ("rt_start", [p], ctypes.c_int), ("rt_close", [p], None), ("rt_destroy", [p], None),
            ("rt_step", [p, _i64], ctypes.c_int), ("rt_status_of", [p, ctypes.POINTER(RtStatus)], None),
            ("rt_enable", [p, _i64], None),
            ("rt_play", [p, ctypes.POINTER(_f64), ctypes.c_int], ctypes.c_int),
            ("rt_set_outputs", [p, _i32], None), ("rt_request_stop", [p, ctypes.c_char_p, _i64], None),
            ("rt_reset", [p, _i64], ctypes.c_int), ("rt_disable", [p], None),
            ("rt_inject_stall", [p, _i64], ctypes.c_int), ("rt_inject_busy", [p, ctypes.c_int], ctypes.c_int),
            ("rt_host_alive", [p], None),
            ("rt_check_config", [ctypes.POINTER(RtConfig), ctypes.c_char_p, ctypes.c_int], ctypes.c_int),
            ("rt_send", [p, ctypes.c_uint32, ctypes.c_int, ctypes.c_char_p], ctypes.c_int),
            ("rt_recv", [p, ctypes.POINTER(RtFrame), ctypes.POINTER(_i64), _i64], ctypes.c_int),
            ("rt_emcy_take", [p, ctypes.POINTER(RtEmcy), ctypes.c_int], ctypes.c_int),
            ("rt_timing", [p, _i64, _i64, ctypes.POINTER(_i64), ctypes.POINTER(_i64), ctypes.POINTER(_i64)],
             ctypes.c_int),
            ("rt_reset_load", [p], None),
            ("rt_probe_wake", [_i64, ctypes.c_int, ctypes.c_int, ctypes.POINTER(_i64)], ctypes.c_int)):
        fn = getattr(lib, name)
        fn.argtypes, fn.restype = args, res
    _lib = lib


def why_not() -> str | None:
    """None where the core can run, else why not (in words for the log)."""
    if not _loaded:
        _load()
    return _why


def probe_wake(period: float, n: int, priority: int) -> tuple[np.ndarray, bool]:
    """How late a bare native thread wakes from n absolute sleeps of `period` s on this machine now (s each),
    and whether it had SCHED_FIFO: the floor under any stream's timing. ControlError where the core is not
    built."""
    why = why_not()
    if why is not None:
        raise ControlError(f"the real-time core cannot run: {why}")
    late = np.zeros(n, np.int64)
    granted = _lib.rt_probe_wake(round(period * 1e9), n, priority, late.ctypes.data_as(ctypes.POINTER(_i64)))
    return late * 1e-9, granted > 0


def fd_of(bus: can.BusABC) -> int | None:
    """The descriptor of `bus` that carries struct can_frame (a CAN_RAW socket, a socket pair's end), or None."""
    sock = getattr(bus, "sock", None) or getattr(bus, "socket", None)
    if isinstance(sock, socket.socket) and sock.fileno() >= 0:
        return sock.fileno()
    return None


def choose(settings: ControlSettings, bus: can.BusABC) -> str:
    """"c" or "python": what [control] rt_core asks for, where it can run; ControlError where "c" cannot."""
    want = settings.rt_core
    if want == "python":
        return "python"
    why = why_not()
    if why is None and settings.valves.backend != "canopen":
        why = 'the valves are on GPIO (the core drives them on the bus only: valves.backend = "canopen")'
    if why is None and fd_of(bus) is None:
        why = f"the bus {type(bus).__name__} has no socket descriptor for the core"
    if why is None:
        return "c"
    if want == "c":
        raise ControlError(f"control.rt_core = \"c\" but {why}")
    log.warning("control: the setpoint stream runs as a Python thread, sharing the GIL: %s", why)
    return "python"


def _config(settings: ControlSettings) -> RtConfig:
    s, b = settings, settings.bus
    c = RtConfig()
    c.n = len(b.nodes)
    for j, node in enumerate(b.nodes):
        c.nodes[j] = node
        c.counts_per_rad[j] = b.scale.counts_per_rad[j]
        c.offset_counts[j] = b.scale.offset_counts[j]
        c.lower[j], c.upper[j] = s.limits.lower[j], s.limits.upper[j]
        c.velocity[j], c.acceleration[j] = s.limits.velocity[j], s.limits.acceleration[j]
    io = s.valves.io
    c.io_node = s.valves.node or 0
    c.master_node = b.master_node
    c.following_error = s.following_error
    c.period_ns = round(s.period * 1e9)
    c.deadline_ns = round(s.deadline * 1e9)
    c.heartbeat_timeout_ns = round(b.heartbeat_timeout * 1e9)
    c.enable_timeout_ns = round(s.enable_timeout * 1e9)
    c.refresh_ns = round(s.valves.refresh * 1e9)
    c.nmt_grace_ns = round(NMT_GRACE_HEARTBEATS * b.node_heartbeat * 1e9)
    # A period that is not positive is the core's to refuse, by name (rt_check_config).
    per = s.period if s.period > 0 else float("inf")
    c.heartbeat_every = max(1, int(b.master_heartbeat / per + 1e-9))
    c.feedback_timeout = s.feedback_timeout
    c.max_missed = s.max_missed_deadlines
    c.missed_window = s.missed_deadline_window
    c.send_sync = 1
    c.priority = s.realtime_priority or CORE_PRIORITY
    c.safe_clear = (1 << io.cylinder) | (1 << io.belt)
    c.io_estop_bit = io.estop_ok if io.estop_ok is not None else -1
    c.n_warnings = len(b.emcy_warnings)
    for k, code in enumerate(b.emcy_warnings):
        c.warnings[k] = code
    c.capacity = max(2, round(MAX_SECONDS / per) + 2)
    c.host_timeout_ns = round(s.host_timeout * 1e9)
    return c


class Core:
    """One core on one descriptor (its own duplicate: the bus that owns `fd` may close it when it likes)."""

    def __init__(self, settings: ControlSettings, fd: int) -> None:
        why = why_not()
        if why is not None:
            raise ControlError(f"the real-time core cannot run: {why}")
        self.lib = _lib
        self.settings = settings
        self.config = _config(settings)
        refusal = ctypes.create_string_buffer(200)
        if self.lib.rt_check_config(ctypes.byref(self.config), refusal, len(refusal)):
            raise ControlError(f"the real-time core refuses its configuration: {refusal.value.decode()}")
        self.handle = self.lib.rt_create(ctypes.byref(self.config), fd)
        if not self.handle:
            raise ControlError(f"the real-time core: no memory, or descriptor {fd} cannot be duplicated")
        # Freed with this object (a status read after close() still finds the last snapshot); not at the
        # interpreter's exit, where a daemon thread may still be inside a call.
        weakref.finalize(self, self.lib.rt_destroy, self.handle).atexit = False
        self.closed = False
        self._closing = threading.Lock()
        self.bus = CoreBus(self)
        self.granted: bool | None = None  # SCHED_FIFO, once started

    def status(self) -> RtStatus:
        """A snapshot of its own (callers on other threads have theirs)."""
        out = RtStatus()
        self.lib.rt_status_of(self.handle, ctypes.byref(out))
        return out

    def close(self) -> None:
        """The thread ended and the descriptor let go (its owner may close it and the number be reused); the
        core refuses every later use of it. Once, from whichever thread comes first."""
        with self._closing:
            if self.closed:
                return
            self.closed = True
        self.lib.rt_close(self.handle)
        self.bus.shutdown()


class CoreBus(can.BusABC):
    """python-can's interface to the frames the core passes through: everything but the PDOs and EMCY it
    consumes (SDO answers, boot-ups and heartbeats for canopen); what is sent leaves with the next cycle, or at
    once while the core's thread is not running (boot)."""

    def __init__(self, core: Core, channel: str = "rt-core", **kwargs) -> None:
        self.core = core
        self.channel_info = "frames passed through the real-time core"
        self._frame, self._stamp = RtFrame(), _i64()
        super().__init__(channel=channel, **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.core.closed:
            raise can.CanOperationError("the real-time core is closed")
        can_id = msg.arbitration_id | (CAN_EFF_FLAG if msg.is_extended_id else 0) | (
            CAN_RTR_FLAG if msg.is_remote_frame else 0)
        if self.core.lib.rt_send(self.core.handle, can_id, msg.dlc, bytes(msg.data).ljust(8, b"\0")) != 0:
            raise can.CanOperationError("the real-time core could not send (its queue full or the wire gone)")

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self.core.closed:
            return None, False
        ns = round((timeout if timeout is not None else 3600.0) * 1e9)
        f = self._frame
        if not self.core.lib.rt_recv(self.core.handle, ctypes.byref(f), ctypes.byref(self._stamp), ns):
            return None, False
        extended = bool(f.id & CAN_EFF_FLAG)
        return can.Message(timestamp=time.time(), arbitration_id=f.id & (0x1FFFFFFF if extended else 0x7FF),
                           is_extended_id=extended, is_remote_frame=bool(f.id & CAN_RTR_FLAG),
                           is_error_frame=bool(f.id & CAN_ERR_FLAG), dlc=f.dlc,
                           data=bytes(f.data)[:f.dlc]), False


class CoreTiming:
    """The core's per-cycle times, with CycleTiming's interface (count, missed, window)."""

    def __init__(self, loop: CoreLoop) -> None:
        self._loop = loop

    @property
    def count(self) -> int:
        return self._loop.core.status().count

    @property
    def missed(self) -> int:
        return self._loop.core.status().missed

    def window(self, first: int, stop: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        core = self._loop.core
        n = max(0, stop - first)
        due, start, end = (np.zeros(n, np.int64) for _ in range(3))
        ptr = ctypes.POINTER(_i64)
        k = core.lib.rt_timing(core.handle, first, stop, due.ctypes.data_as(ptr), start.ctypes.data_as(ptr),
                               end.ctypes.data_as(ptr))
        return due[:k], start[:k], end[:k]


class CoreLoop:
    """The control loop on the real-time core: ControlLoop's interface, the cycle in C.

    Python's part is what may be slow: sampling a trajectory ahead at the period, the enum and message of a
    fault, the EMCY log. A stalled Python side leaves the core streaming the buffer it has, and every check
    and the stop ramp with it.
    """

    rt_core = "c"

    def __init__(self, settings: ControlSettings, master: Master, core: Core, clock: Clock) -> None:
        self.settings, self.master, self.core, self.clock = settings, master, core, clock
        self.period = settings.period
        self.period_ns = round(settings.period * 1e9)
        self.scale = settings.bus.scale
        self.io = settings.valves.io
        self.timing = CoreTiming(self)
        self.periodic_sync = False
        self._started = False
        self._lock = threading.Lock()  # one caller hands the core a buffer at a time
        n = len(settings.bus.nodes)
        sw = (_i32 * n)(*master.statusword)
        pos = (_i32 * n)(*master.position)
        core.lib.rt_seed(core.handle, sw, pos, master.inputs, clock.now_ns())
        self._fault: Fault | None = None
        self._also = 0  # the kinds logged as also latched
        self._fault_lock = threading.Lock()

    # ---- commands -----------------------------------------------------------------------------------

    def start(self) -> None:
        if self._started:
            raise ControlError("the control loop is already running")
        if self.core.closed:
            raise ControlError("the real-time core is closed")
        granted = self.core.lib.rt_start(self.core.handle)
        if granted < 0:
            raise ControlError("the real-time core's thread did not start")
        self.core.granted = bool(granted)
        self._started = True
        locked = self.core.status().mem_locked
        if locked > 0:
            log.info("control: the process's memory is locked (mlockall): no page of it is swapped out")
        else:
            log.warning("control: mlockall refused (%s): a page the core touches may be swapped out; give the "
                        "service LimitMEMLOCK=infinity", os.strerror(-locked))
        prio = self.core.config.priority
        if granted:
            log.info("control: the real-time core streams at SCHED_FIFO %d, off the GIL", prio)
        else:
            log.warning("control: the real-time core runs at normal priority (SCHED_FIFO %d refused: give the "
                        "service LimitRTPRIO, see the README)", prio)

    def enable(self) -> None:
        st = self.status
        if st.mode is Mode.DISABLED and st.fault is not None:
            log.warning("control: enable refused: %s is latched (reset)", st.fault)
        self.core.lib.rt_enable(self.core.handle, self.clock.now_ns())

    def play(self, trajectory: JointTrajectory) -> None:
        """Play trajectory from its t = 0 at the next cycle, sampled here at the period into the core's buffer."""
        st = self.status
        if st.mode not in (Mode.HOLDING, Mode.MOVING):
            raise ControlError(f"cannot move while {st.mode.value}" + (f" ({st.fault})" if st.fault else ""))
        k = last_sample(trajectory.duration, self.period)
        t = np.minimum(np.arange(k + 1) * self.period, trajectory.duration)
        q = np.ascontiguousarray(trajectory.sample_many(t)[0], dtype=np.float64)
        if q.shape[0] > self.core.config.capacity:
            raise ControlError(f"a motion of {trajectory.duration:.1f} s is longer than the core takes "
                               f"({MAX_SECONDS:.0f} s)")
        ptr = q.ctypes.data_as(ctypes.POINTER(_f64))
        with self._lock:  # one caller hands the core a buffer at a time; the later play wins, as on the Python loop
            r = self.core.lib.rt_play(self.core.handle, ptr, q.shape[0])
        if r == PLAY_ANSWERS.index("refused: the mode takes no motion"):
            st = self.status
            raise ControlError(f"cannot move while {st.mode.value}" + (f" ({st.fault})" if st.fault else ""))
        if r != 0:
            raise ControlError(f"the real-time core: the motion {PLAY_ANSWERS[r]}")

    def set_valves(self, outputs: ValveOutputs) -> None:
        io = self.io
        byte = (outputs.gripper_closed << io.gripper) | (outputs.cylinder_extended << io.cylinder) | (
            outputs.belt_running << io.belt)
        s = self.core.status()
        if s.fault_kind and byte != s.outputs:
            log.warning("control: valve change refused while faulted (%s)", self.status.fault)
        self.core.lib.rt_set_outputs(self.core.handle, byte)

    def request_stop(self, reason: str = "stop requested") -> None:
        self.core.lib.rt_request_stop(self.core.handle, reason.encode()[:200], self.clock.now_ns())

    def reset(self) -> None:
        """Start every node again (NMT: one whose communication reset is pre-operational), clear a latched
        fault and re-enable; a cause still present latches again at once."""
        st = self.status
        if st.fault is None or st.mode not in (Mode.FAULTED, Mode.DISABLED):
            return
        log.info("control: reset of %s", st.fault)
        self.master.bus.send(can.Message(arbitration_id=0x000, data=bytes([NMT_START, 0]), is_extended_id=False))
        self.core.lib.rt_reset(self.core.handle, self.clock.now_ns())

    def host_alive(self) -> None:
        """The cell calls in, once a step: the core's host watchdog (control.host_timeout) counts from here."""
        self.core.lib.rt_host_alive(self.core.handle)

    def inject_stall(self, seconds: float) -> None:
        """Fault injection (the twin's catalogue): every cycle's frames leave `seconds` late. Refused on the
        line's CAN_RAW socket."""
        if self.core.lib.rt_inject_stall(self.core.handle, round(seconds * 1e9)) != 0:
            raise ControlError("fault injection is the twin's: refused on a CAN socket")

    def inject_busy(self, sends: int) -> None:
        """Fault injection: the next `sends` sends find the transmit queue full (negative: every one)."""
        if self.core.lib.rt_inject_busy(self.core.handle, sends) != 0:
            raise ControlError("fault injection is the twin's: refused on a CAN socket")

    # ---- status -------------------------------------------------------------------------------------

    @property
    def status(self) -> Status:
        s = self.core.status()
        n = len(self.settings.bus.nodes)
        self._log_emcy()
        kind = KINDS[s.fault_kind]
        fault = None
        with self._fault_lock:  # one Fault (and one log line) per latch, whichever thread asks first
            if kind is not None:
                f = self._fault
                if f is None or f.cycle != s.fault_cycle or f.kind is not kind:
                    f = self._fault = Fault(kind, self._message(kind, s.fault_msg.decode(errors="replace")),
                                            s.fault_cycle, s.fault_time_ns)
                    self._also = 1 << s.fault_kind
                    log.error("control: FAULT %s; valves safe", f)
                fault = f
                for k, other in enumerate(KINDS):  # as the Python loop logs them: each further cause once
                    if other is not None and s.also >> k & 1 and not self._also >> k & 1:
                        log.error("control: also %s (latched: %s)", other.value, f)
                self._also |= s.also
            else:
                self._fault, self._also = None, 0
        io = self.io
        out = s.outputs
        fresh = s.inputs_age <= self.settings.feedback_timeout

        def bit(b: int | None) -> bool | None:
            return None if b is None or not fresh else bool(s.inputs >> b & 1)

        return Status(mode=MODES[s.mode], fault=fault, cycle=s.cycle, q_command=np.array(s.q_command[:n]),
                      q_actual=np.array(s.q_actual[:n]),
                      drives=tuple(cia402.state_of(s.statusword[j]) for j in range(n)),
                      valves=ValveOutputs(gripper_closed=bool(out >> io.gripper & 1),
                                          cylinder_extended=bool(out >> io.cylinder & 1),
                                          belt_running=bool(out >> io.belt & 1)),
                      inputs=ValveInputs(gripper_closed=bit(io.gripper_closed), estop_released=bit(io.estop_ok)),
                      missed_deadlines=s.missed)

    @staticmethod
    def _message(kind: FaultKind, msg: str) -> str:
        if kind is FaultKind.EMCY and " EMCY 0x" in msg:  # the description as canopen names the code
            code = int(msg.split(" EMCY 0x")[1][:4], 16)
            desc = EmcyError(code, 0, b"", 0.0).get_desc()
            msg = msg.replace(f"0x{code:04X}", f"0x{code:04X} {desc}" if desc else f"0x{code:04X}", 1)
        return msg

    def _log_emcy(self) -> None:
        got = (RtEmcy * 16)()
        k = self.core.lib.rt_emcy_take(self.core.handle, got, len(got))
        for e in got[:k]:
            desc = EmcyError(e.code, e.reg, b"", 0.0).get_desc()
            if e.latched:
                continue  # the fault's own log line
            if e.code & 0xFF00:
                log.warning("control: node %d: EMCY 0x%04X %s (a warning by bus.emcy_warnings)", e.node, e.code,
                            desc)
            else:
                log.info("control: node %d: EMCY error reset", e.node)

    @property
    def running(self) -> bool:
        """The core's thread is started and not yet closed."""
        return self._started

    @property
    def died(self) -> BaseException | None:
        """Why the core's thread ended while the cell still counted on it (None while it runs, or once closed)."""
        if self._started and self.core.status().died:
            return ControlError("the real-time core's thread has ended")
        return None

    @property
    def bits(self) -> float:
        return self.core.status().bits

    def reset_load(self) -> None:
        self.core.lib.rt_reset_load(self.core.handle)

    def step(self) -> None:
        """One cycle now, in the caller's thread: lockstep on a ManualClock, never beside start()."""
        if self._started:
            raise ControlError("the core's thread is running: it alone runs the cycles")
        if self.core.closed:
            raise ControlError("the real-time core is closed")
        self.core.lib.rt_step(self.core.handle, self.clock.now_ns())

    def wait_for(self, predicate: Callable[[Status], bool], timeout: float) -> Status:
        return wait_for(lambda: self.status, predicate, timeout)

    def disable(self) -> None:
        """Bring the arm to rest and disable every drive, carried out whatever latches meanwhile (the host
        watchdog no longer watches: the host asks this as it closes)."""
        self.core.lib.rt_disable(self.core.handle)

    def undisabled(self) -> tuple[int, ...]:
        """The joints (1-based) whose drives have not confirmed that they are disabled: not reporting, or
        energised (none once the loop is disabled)."""
        s = self.core.status()
        if MODES[s.mode] is Mode.DISABLED:
            return ()
        return tuple(j + 1 for j in range(len(self.settings.bus.nodes))
                     if s.feedback_age[j] > self.settings.feedback_timeout
                     or cia402.state_of(s.statusword[j]) in cia402.ENERGISED)

    def close(self, timeout: float = 3.0) -> tuple[int, ...]:
        """Bring the arm to rest, disable the drives (whatever latches meanwhile), end the core's thread and let
        go of the descriptor: the joints (1-based) whose drives did not confirm within `timeout` s that they
        are disabled."""
        if self.core.closed:
            return ()
        unconfirmed: tuple[int, ...] = ()
        if self._started:
            self.disable()
            try:
                self.wait_for(lambda s: s.mode is Mode.DISABLED, timeout)
            except TimeoutError:
                pass
            unconfirmed = self.undisabled()
            self._started = False
            report_disable(unconfirmed, self.status)
        self.core.close()
        return unconfirmed
