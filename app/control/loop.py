"""The control thread: one cycle per SYNC period, the only writer to the bus once the drives are booted.

Each cycle: take the frames that came in, check every fault source, compute and validate the setpoints
(hold, trajectory, stop ramp), send SYNC (where the loop is the SYNC source), then the setpoints with the
controlwords, our heartbeat and the valve outputs. SYNC goes first, as on the real-time core: the setpoints
sent inside the synchronous window after SYNC k are what the drives latch at SYNC k+1. Other threads talk
to it through a command queue and read the latest Status; nothing else is shared.

A fault latches with its first cause, puts the valves in their safe state and stops the arm: our stop
ramp, then Quick Stop Active (the drives hold), or, where we cannot play a ramp in time, the drives' own
quick stop at once. Nothing moves again until reset(). If this thread dies or hangs, our heartbeat stops
and every drive quick-stops by itself (0x6007), the I/O node drops the cylinder and belt (0x6206).
"""

from __future__ import annotations

import enum
import gc
import logging
import math
import os
import queue
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from app.control import cia402
from app.control.cia402 import State
from app.control.clock import Clock, Ticker
from app.control.master import NMT_NAMES, NMT_OPERATIONAL, Master
from app.control.settings import ControlSettings
from app.control.supervisor import DRIVE_STOPS, Fault, FaultKind, SetpointGuard, StopRamp
from app.control.valves import ValveInputs, ValveOutputs, Valves
from app.errors import CellError
from app.planning.trajectory import JointTrajectory

log = logging.getLogger(__name__)

# The position a drive reports answers the setpoint sent this many cycles before. With SYNC sent first, as
# this loop and the real-time core do: a cycle until the next SYNC latches it, one to move before the SYNC
# after samples it, and that report is read the cycle after. With SYNC from the kernel's broadcast manager
# (periodic) the setpoints go half-way between two SYNCs and are latched at the next: one cycle less.
FEEDBACK_DELAY = 3
PERIODIC_FEEDBACK_DELAY = 2


class Mode(enum.Enum):
    DISABLED = "disabled"
    ENABLING = "enabling"
    HOLDING = "holding"
    MOVING = "moving"
    STOPPING = "stopping"
    FAULTED = "faulted"
    DISABLING = "disabling"


FOLLOWING = (Mode.HOLDING, Mode.MOVING, Mode.STOPPING)  # modes in which every drive must be enabled


def last_sample(duration: float, period: float) -> int:
    """The index of a trajectory's last setpoint, sampled at the period from t = 0 with its end as the last (either
    stream: the same samples, the same cycle it ends on)."""
    return int(math.ceil(duration / period - 1e-9))


class ControlError(CellError, RuntimeError):
    """A request the loop cannot take in its present mode (e.g. a motion while faulted)."""


def report_disable(unconfirmed: tuple[int, ...], status: Status) -> None:
    """The close's last word: every drive disabled, or which did not confirm it (either stream)."""
    if not unconfirmed:
        log.info("control: closed, every drive disabled%s", f" (after {status.fault})" if status.fault else "")
        return
    states = ", ".join(f"joint {j}: {status.drives[j - 1].value}" for j in unconfirmed)
    log.error("control: closed, but drive(s) of joint(s) %s did not confirm that they are disabled (%s); they "
              "stop on their own watch of our heartbeat", ", ".join(map(str, unconfirmed)), states)


@dataclass(frozen=True)
class Status:
    mode: Mode
    fault: Fault | None
    cycle: int
    q_command: np.ndarray
    q_actual: np.ndarray
    drives: tuple[State, ...]
    valves: ValveOutputs
    inputs: ValveInputs
    missed_deadlines: int


class CycleTiming:
    """Per-cycle times (ns) in a ring of the last `capacity` cycles: scheduled, started, work done."""

    def __init__(self, capacity: int) -> None:
        self.due = np.zeros(capacity, dtype=np.int64)
        self.start = np.zeros(capacity, dtype=np.int64)
        self.end = np.zeros(capacity, dtype=np.int64)
        self.count = 0
        self.missed = 0

    def record(self, due: int, start: int, end: int) -> None:
        i = self.count % self.due.size
        self.due[i], self.start[i], self.end[i] = due, start, end
        self.count += 1

    def window(self, first: int, stop: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """due, start, end of cycles first..stop-1 (counted from 0), as far as the ring still holds them."""
        first = max(first, self.count - self.due.size)
        idx = np.arange(first, min(stop, self.count)) % self.due.size
        return self.due[idx], self.start[idx], self.end[idx]


def realtime(priority: int, who: str) -> bool:
    """Put the calling thread in SCHED_FIFO at `priority` (0: leave it); False where the OS refuses."""
    if priority <= 0:
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as e:
        log.warning("%s: SCHED_FIFO %d refused (%s); running at normal priority", who, priority, e)
        return False
    return True


BOOST_NICE = -10  # a thread that must not sit preempted holding the GIL while the loop waits for it


def boost(who: str, nice: int = BOOST_NICE) -> bool:
    """Give the calling thread a larger share of a busy CPU than other processes' (a negative nice value), not
    real-time priority: a CPU-bound thread at SCHED_FIFO would run into the kernel's real-time throttling,
    which then stalls the control loop too. False where the OS refuses."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)
    except (OSError, AttributeError) as e:
        if nice:
            log.warning("%s: nice %d refused (%s)", who, nice, e)
        return False
    return True


def wait_for(status: Callable[[], Status], predicate: Callable[[Status], bool], timeout: float,
             died: Callable[[], BaseException | None] = lambda: None) -> Status:
    """Poll status() every 2 ms until predicate holds (ControlError once the stream died, TimeoutError with the
    last status after timeout s): either stream's wait_for."""
    end = time.monotonic() + timeout
    while True:
        st = status()
        if predicate(st):
            return st
        if died() is not None:
            raise ControlError(f"the control loop died: {died()!r}")
        if time.monotonic() > end:
            raise TimeoutError(f"control: still {st.mode.value} after {timeout} s (fault: {st.fault})")
        time.sleep(0.002)


class ControlLoop:
    rt_core = "python"

    def __init__(self, settings: ControlSettings, master: Master, valves: Valves, clock: Clock,
                 timing_capacity: int = 1 << 16) -> None:
        self.settings, self.master, self.valves, self.clock = settings, master, valves, clock
        self.scale = settings.bus.scale
        self.period = settings.period
        self.period_ns = round(settings.period * 1e9)
        self.deadline_ns = round(settings.deadline * 1e9)
        self.guard = SetpointGuard(settings.limits, settings.period)
        self.timing = CycleTiming(timing_capacity)
        self._commands: queue.SimpleQueue[tuple] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._stop_thread = threading.Event()
        self.periodic_sync = settings.bus.sync_source == "periodic" or (
            settings.bus.sync_source == "auto" and type(master.bus).__name__ == "SocketcanBus")
        self.heartbeat_every = max(1, int(settings.bus.master_heartbeat / settings.period + 1e-9))
        self.feedback_delay = PERIODIC_FEEDBACK_DELAY if self.periodic_sync else FEEDBACK_DELAY
        self.host_calls = 0  # bumped by the cell (host_alive), read by the loop's host watchdog
        self._host_seen = (0, 0)  # (calls, when) as the loop last saw them
        self._closing = False  # a disable was asked: it is carried out whatever latches meanwhile
        self._disable_at = 0  # cycle from which the drives' own stop has had its time
        self._sync_ns = 0
        # Loop-thread state.
        n = len(settings.bus.nodes)
        self.mode = Mode.DISABLED
        self.fault: Fault | None = None
        self._also: set[FaultKind] = set()
        self.cycle = 0
        self._history: deque[np.ndarray] = deque(maxlen=self.feedback_delay + 1)
        self._controlwords = [cia402.CW_DISABLE_VOLTAGE] * n
        self._trajectory: JointTrajectory | None = None
        self._sample = 0  # of the trajectory being played
        self._last = 0  # its last sample's index
        self._hold: np.ndarray | None = None
        self._ramp: StopRamp | None = None
        self._after_ramp = Mode.FAULTED
        self._enable_deadline = 0
        self._enabled_for = 0
        self._misses: deque[int] = deque()
        self._outputs = ValveOutputs()
        self.died: BaseException | None = None
        self._publish(self.scale.to_rad(master.position), self._states())

    # ---- any thread ------------------------------------------------------------------------------

    def start(self) -> None:
        """Start the control thread (the master must have booted); the drives stay disabled until enable().

        Sets two things for the whole process: the GIL switch interval (control.gil_switch_interval), and
        gc.freeze() of everything allocated so far, so the collector's full passes stay short instead of
        walking every object of the process (torch's included) while the loop waits for the GIL.
        """
        if self._thread is not None:
            raise ControlError("the control loop is already running")
        sys.setswitchinterval(self.settings.gil_switch_interval)
        gc.freeze()
        log.info("control: the setpoint stream runs as a Python thread (control.rt_core = %r)",
                 self.settings.rt_core)
        self._thread = threading.Thread(target=self._run, name="control", daemon=True)
        self._thread.start()

    def enable(self) -> None:
        self._commands.put(("enable",))

    def play(self, trajectory: JointTrajectory) -> None:
        """Play trajectory from its t = 0 at the next cycle. It must start where the arm is held."""
        st = self.status
        if st.mode not in (Mode.HOLDING, Mode.MOVING):
            raise ControlError(f"cannot move while {st.mode.value}" + (f" ({st.fault})" if st.fault else ""))
        self._commands.put(("play", trajectory))

    def set_valves(self, outputs: ValveOutputs) -> None:
        self._commands.put(("valves", outputs))

    def request_stop(self, reason: str = "stop requested") -> None:
        """A controlled stop and a latched fault with `reason` as its cause."""
        self._commands.put(("stop", reason))

    def host_alive(self) -> None:
        """The cell calls in, once a step: the loop's host watchdog (control.host_timeout) counts from here."""
        self.host_calls += 1

    def reset(self) -> None:
        """Start every node again (NMT), clear a latched fault and re-enable; a cause still present latches
        again at once."""
        self._commands.put(("reset",))

    @property
    def status(self) -> Status:
        return self._status

    @property
    def running(self) -> bool:
        """The control thread is started and not yet closed."""
        return self._thread is not None

    def step(self) -> None:
        """One cycle now, in the caller's thread: for lockstep simulation on a ManualClock, never beside start()."""
        if self._thread is not None:
            raise ControlError("the control thread is running: it alone runs the cycles")
        now = self.clock.now_ns()
        self._tick(now, now, 0)

    def wait_for(self, predicate: Callable[[Status], bool], timeout: float) -> Status:
        """Poll the status until predicate holds; raises TimeoutError with the last status."""
        return wait_for(lambda: self.status, predicate, timeout, lambda: self.died)

    def disable(self) -> None:
        """Bring the arm to rest and disable every drive, carried out whatever latches meanwhile (the host
        watchdog no longer watches: the host asks this as it closes)."""
        self._commands.put(("disable",))

    def _undisabled(self, states: list[State] | tuple[State, ...]) -> tuple[int, ...]:
        timeout = self.settings.feedback_timeout
        return tuple(j + 1 for j, (st, age) in enumerate(zip(states, self.master.feedback_age, strict=True))
                     if age > timeout or st in cia402.ENERGISED)

    def undisabled(self) -> tuple[int, ...]:
        """The joints (1-based) whose drives have not confirmed that they are disabled: not reporting, or
        energised (none once the loop is disabled)."""
        st = self.status
        return () if st.mode is Mode.DISABLED else self._undisabled(st.drives)

    def close(self, timeout: float = 3.0) -> tuple[int, ...]:
        """Bring the arm to rest, disable the drives (whatever latches meanwhile) and end the thread: the joints
        (1-based) whose drives did not confirm within `timeout` s that they are disabled."""
        if self._thread is None:
            return ()
        self.disable()
        try:
            self.wait_for(lambda s: s.mode is Mode.DISABLED, timeout)
        except (TimeoutError, ControlError):
            pass
        unconfirmed = self.undisabled()
        self._stop_thread.set()
        self._thread.join(timeout)
        self._thread = None
        report_disable(unconfirmed, self.status)
        return unconfirmed

    # ---- the control thread -----------------------------------------------------------------------

    def _run(self) -> None:
        realtime(self.settings.realtime_priority, "control")
        m = self.master
        try:
            if self.periodic_sync:
                start = m.start_periodic_sync() + self.period_ns // 2  # setpoints half-way between SYNCs
            else:
                start = self.clock.now_ns()
            ticker = Ticker(self.clock, self.period_ns, start + self.period_ns)
            while not self._stop_thread.is_set():
                due, skipped = ticker.wait()
                begin = self.clock.now_ns()
                self._tick(due, begin, skipped)
                ticker.started(begin if self.periodic_sync else self._sync_ns)
        except BaseException as e:
            self.died = e
            log.exception("control: the loop died; the drives stop on our missing heartbeat")
        finally:
            m.stop_periodic_sync()

    def _tick(self, due: int, begin: int, skipped: int) -> None:
        self._cycle(begin)
        end = self.clock.now_ns()
        self.timing.record(due, begin, end)
        if skipped or end > due + self.deadline_ns:
            self.timing.missed += 1 + skipped
            self._misses.extend([self.cycle] * (1 + skipped))

    def _states(self) -> list[State]:
        return [cia402.state_of(sw) for sw in self.master.statusword]

    def _publish(self, q_actual: np.ndarray, states: list[State]) -> None:
        q_cmd = self._history[-1] if self._history else q_actual
        self._status = Status(mode=self.mode, fault=self.fault, cycle=self.cycle, q_command=q_cmd,
                              q_actual=q_actual, drives=tuple(states), valves=self._outputs,
                              inputs=self.valves.inputs(), missed_deadlines=self.timing.missed)

    def _cycle(self, now: int) -> None:
        m = self.master
        self.cycle += 1
        m.poll()
        q_actual = self.scale.to_rad(m.position)
        states = self._states()
        self._take_commands(now)
        self._check(now, states, q_actual)
        controlwords, q = self._setpoints(now, states, q_actual)
        # A drive that is not enabled ignores its target; send where it is, so it cannot jump when re-enabled.
        enabled = [st is State.OPERATION_ENABLED for st in states]
        m.send_by = time.monotonic_ns() + self.deadline_ns  # a full transmit queue is tried again until then
        if self.periodic_sync:
            m.count_periodic_sync()
        else:
            m.send_sync()
            self._sync_ns = self.clock.now_ns()
        m.send_setpoints(controlwords, self.scale.to_counts(np.where(enabled, q, q_actual)))
        if self.cycle % self.heartbeat_every == 0:
            m.send_heartbeat()
        self.valves.apply(self._outputs, now)
        self._controlwords = controlwords
        self._history.append(q)
        self._publish(q_actual, states)

    def _take_commands(self, now: int) -> None:
        while True:
            try:
                cmd = self._commands.get_nowait()
            except queue.Empty:
                return
            what = cmd[0]
            if what == "valves":
                if self.fault is None:
                    self._outputs = cmd[1]
                else:
                    log.warning("control: valve change refused while faulted (%s)", self.fault)
            elif what == "play":
                if self.mode in (Mode.HOLDING, Mode.MOVING):
                    self._trajectory, self._sample = cmd[1], 0
                    self._last = last_sample(cmd[1].duration, self.period)
                    self.mode = Mode.MOVING
                else:
                    log.warning("control: motion refused while %s", self.mode.value)
            elif what == "stop":
                self._latch(FaultKind.STOP_REQUEST, cmd[1], now)
            elif what == "enable" and self.mode is Mode.DISABLED:
                if self.fault is None:
                    self._closing = False
                    self._start_enabling(now)
                else:
                    log.warning("control: enable refused: %s is latched (reset)", self.fault)
            elif what == "reset" and (self.mode is Mode.FAULTED or (self.mode is Mode.DISABLED and self.fault)):
                log.info("control: reset of %s", self.fault)
                self.fault, self._also = None, set()
                self.master.bus_error = None
                self.master.emcy.clear()
                self._misses.clear()
                self.master.restart(now)
                self._host_seen = (self.host_calls, now)
                self._closing = False
                self._start_enabling(now)
            elif what == "disable":
                self._disable()

    def _start_enabling(self, now: int) -> None:
        self.mode = Mode.ENABLING
        self._enabled_for = 0
        self._enable_deadline = now + round(self.settings.enable_timeout * 1e9)

    def _disable(self) -> None:
        """Carried out whatever latches meanwhile; the host, which asks this as it closes, is no longer watched.
        Faulted: on to disabling once any stop the drives make themselves has had its time (_setpoints)."""
        self._closing = True
        if self.mode in (Mode.HOLDING, Mode.MOVING):
            self._begin_ramp(Mode.DISABLING)
        elif self.mode is Mode.STOPPING:
            self._after_ramp = Mode.DISABLING
        elif self.mode in (Mode.ENABLING, Mode.DISABLED):
            self.mode = Mode.DISABLING

    def _velocity(self) -> tuple[np.ndarray, np.ndarray]:
        h = self._history
        q = h[-1]
        return q, (q - h[-2]) / self.period if len(h) > 1 else np.zeros_like(q)

    def _begin_ramp(self, after: Mode) -> None:
        q, v = self._velocity()
        self._ramp = StopRamp(q, v, self.settings.limits.acceleration, self.period)
        self._after_ramp = after
        self._trajectory = None
        self.mode = Mode.STOPPING

    def _drives_stop(self) -> None:
        """Quick Stop to every drive, on their own ramp (0x6085, our acceleration); a disable waits until that
        ramp has had its time and the drives' reports have caught up."""
        self.mode = Mode.FAULTED
        self._trajectory = None
        n = 0
        if self._history:
            _, v = self._velocity()
            n = StopRamp(self._history[-1], v, self.settings.limits.acceleration, self.period).n
        self._disable_at = self.cycle + n + self.feedback_delay + 1

    def _latch(self, kind: FaultKind, message: str, now: int) -> None:
        if self.fault is not None:
            if kind not in self._also:
                self._also.add(kind)
                log.error("control: also %s: %s (latched: %s)", kind.value, message, self.fault)
            if kind in DRIVE_STOPS and self.mode is Mode.STOPPING:
                self._drives_stop()
            return
        self.fault = Fault(kind, message, self.cycle, now)
        self._also = {kind}
        self._outputs = self._outputs.safe()
        if self.mode is Mode.DISABLING or (self.mode is Mode.DISABLED and self._closing):
            reaction = "the disable goes on"
        elif self.mode is Mode.STOPPING and kind not in DRIVE_STOPS:
            if self._after_ramp is not Mode.DISABLING:
                self._after_ramp = Mode.FAULTED
            reaction = (f"the stop ramp goes on ({self._ramp.n - self._ramp.k} cycles), then "
                        f"{'disable' if self._closing else 'hold'}")
        elif kind in DRIVE_STOPS or self.mode not in (Mode.HOLDING, Mode.MOVING) or len(self._history) < 2:
            self._drives_stop()
            reaction = "drives quick-stop themselves" + (", then disable" if self._closing else "")
        else:
            self._begin_ramp(Mode.FAULTED)
            reaction = f"stop ramp of {self._ramp.n} cycles, then hold"
        log.error("control: FAULT %s; %s; valves safe", self.fault, reaction)

    def _check(self, now: int, states: list[State], q_actual: np.ndarray) -> None:
        m, s = self.master, self.settings
        if m.bus_error is not None:
            self._latch(FaultKind.BUS_OFF, m.bus_error, now)
        window_start = self.cycle - s.missed_deadline_window
        while self._misses and self._misses[0] <= window_start:
            self._misses.popleft()
        if len(self._misses) >= s.max_missed_deadlines:
            self._latch(FaultKind.MISSED_DEADLINES, f"{len(self._misses)} cycles late within "
                        f"{s.missed_deadline_window} cycles", now)
        for e in m.emcy:
            if e.code & 0xFF00 and not (e.register == 0 and e.code in s.bus.emcy_warnings):
                self._latch(FaultKind.EMCY, f"node {e.node}: EMCY 0x{e.code:04X} {e.description} "
                            f"(error register 0x{e.register:02X})", now)
            elif e.code & 0xFF00:
                log.warning("control: node %d: EMCY 0x%04X %s (a warning by bus.emcy_warnings)", e.node, e.code,
                            e.description)
            else:
                log.info("control: node %d: EMCY error reset", e.node)
        m.emcy.clear()
        timeout_ns = round(s.bus.heartbeat_timeout * 1e9)
        for node in m.nodes:
            age = now - m.heartbeat_ns[node]
            if age > timeout_ns:
                self._latch(FaultKind.HEARTBEAT, f"node {node}: no heartbeat for {age / 1e6:.0f} ms", now)
            elif m.nmt_state[node] != NMT_OPERATIONAL and now > m.nmt_grace_until:
                st = m.nmt_state[node]
                self._latch(FaultKind.HEARTBEAT, f"node {node}: NMT {NMT_NAMES.get(st, st)}", now)
        grace = now <= m.nmt_grace_until  # after a reset: a drive back to operational may not have sent yet
        for j, age in enumerate(m.feedback_age):
            if age > s.feedback_timeout and not grace:
                self._latch(FaultKind.FEEDBACK_LOST,
                            f"joint {j + 1} (node {s.bus.nodes[j]}): no position for {age} cycles", now)
        if m.io_node is not None and m.inputs_age > s.feedback_timeout and not grace:
            self._latch(FaultKind.FEEDBACK_LOST, f"I/O node {m.io_node}: no inputs for {m.inputs_age} cycles", now)
        if self.valves.inputs().estop_released is False:
            self._latch(FaultKind.ESTOP, "e-stop pressed", now)
        if self.mode in FOLLOWING:
            for j, st in enumerate(states):
                if st is not State.OPERATION_ENABLED:
                    self._latch(FaultKind.DRIVE_FAULT, f"joint {j + 1} (node {s.bus.nodes[j]}): {st.value}", now)
                elif m.statusword[j] & cia402.SW_FOLLOWING_ERROR:
                    self._latch(FaultKind.FOLLOWING_ERROR,
                                f"joint {j + 1}: the drive reports its following error window exceeded", now)
            if len(self._history) == self._history.maxlen:
                err = np.abs(q_actual - self._history[-self.feedback_delay])
                fresh = np.array(m.feedback_age) == 0
                over = np.flatnonzero(fresh & (err > s.following_error))
                if over.size:
                    j = over[0]
                    self._latch(FaultKind.FOLLOWING_ERROR,
                                f"joint {j + 1}: following error {err[j]:.4f} rad > {s.following_error}", now)
        if not self._closing:
            calls, seen = self._host_seen
            if self.host_calls != calls:
                self._host_seen = (self.host_calls, now)
            elif calls and now - seen > round(s.host_timeout * 1e9):
                self._latch(FaultKind.HOST_TIMEOUT, f"host: the cell has not called in for {(now - seen) / 1e6:.0f} "
                            f"ms (control.host_timeout {s.host_timeout * 1e3:.0f} ms)", now)
        if self.mode is Mode.ENABLING and now > self._enable_deadline:
            late = [f"joint {j + 1}: {st.value}" for j, st in enumerate(states) if st is not State.OPERATION_ENABLED]
            self._latch(FaultKind.ENABLE_TIMEOUT, "not enabled in time: " + ", ".join(late), now)

    def _motion_setpoint(self) -> np.ndarray:
        if self.mode is Mode.HOLDING:
            return self._hold
        if self.mode is Mode.MOVING:
            traj = self._trajectory
            q = traj.sample(min(self._sample * self.period, traj.duration))[0]
            self._sample += 1
            if self._sample > self._last:
                self.mode, self._hold, self._trajectory = Mode.HOLDING, q, None
            return q
        return self._ramp.next()

    def _setpoints(self, now: int, states: list[State], q_actual: np.ndarray) -> tuple[list[int], np.ndarray]:
        n = len(states)
        if self.mode is Mode.ENABLING:
            cws = [cia402.towards_enabled(st, cw) for st, cw in zip(states, self._controlwords, strict=True)]
            # A statusword answers the controlword of FEEDBACK_DELAY cycles before: only that many cycles of
            # Operation Enabled while we asked for it mean the drives are enabled (not a stale report).
            asked = all(cw == cia402.CW_ENABLE_OPERATION for cw in self._controlwords)
            enabled = asked and all(st is State.OPERATION_ENABLED for st in states)
            self._enabled_for = self._enabled_for + 1 if enabled else 0
            if self._enabled_for > self.feedback_delay:
                self.mode, self._hold = Mode.HOLDING, q_actual
                self._history.clear()
                self._history.append(q_actual)
                log.info("control: all drives enabled, holding")
            return cws, q_actual
        if self.mode is Mode.FAULTED and self._closing and self.cycle >= self._disable_at:
            self.mode = Mode.DISABLING
        if self.mode is Mode.DISABLING:
            # Disabled: every drive reports, and none is energised. One that does not report cannot confirm: the
            # disable goes on being sent (a bus back from bus-off delivers it), and close() says which did not.
            if not self._undisabled(states):
                self.mode = Mode.DISABLED
                log.info("control: drives disabled")
        if self.mode in (Mode.DISABLED, Mode.DISABLING):
            return [cia402.CW_DISABLE_VOLTAGE] * n, q_actual
        if self.mode is Mode.FAULTED:
            return [cia402.CW_QUICK_STOP] * n, q_actual
        q = self._motion_setpoint()
        why = self.guard.check(q, self._history[-1], self._history[-2] if len(self._history) > 1 else
                               self._history[-1])
        if why is not None:
            was_ramp = self.mode is Mode.STOPPING
            self._latch(FaultKind.INVALID_SETPOINT, why, now)
            if was_ramp or self.mode is not Mode.STOPPING:
                self.mode = Mode.FAULTED
                return [cia402.CW_QUICK_STOP] * n, q_actual
            q = self._ramp.next()
        if self.mode is Mode.STOPPING and self._ramp.done:
            self.mode = self._after_ramp
            self._ramp = None
        cws = [cia402.CW_ENABLE_OPERATION if st is State.OPERATION_ENABLED else cia402.CW_QUICK_STOP
               for st in states]
        return cws, q
