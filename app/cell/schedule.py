"""The two schedulers of the one assembled cell (app.cell.assembly).

- `RealTime`: the service's, on the line or on the twin. The control loop on its own thread (the only writer
  to the bus), perception on its own thread, and the caller's thread stepping the cell once a period on the
  monotonic clock, which is the cell's clock: frame stamps are on it too.
- `Lockstep`: benches, tests and `app run`, on a simulated clock. Nothing runs by itself: each step is a frame
  when one is due (its results reach the tracker after the configured perception latency, stamped with the
  capture time), one cycle of the control loop, the plant's answer to it, and one step of the cycle, so a
  run is deterministic for a seed and faster than real time.

Both start the same way (the drives enabled and holding) and close the same way, in reverse order of
opening: perception, the loop (drives disabled), the plant's parts.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Protocol

from app.cell.assembly import Cell, StartError
from app.control.clock import ManualClock
from app.control.loop import ControlError, Mode, Status, boost
from app.perception.frame import Frame
from app.perception.pipeline import PerceptionThread

log = logging.getLogger("cell")


SAFE_STOP_S = 5.0  # the longest a controlled stop may take: a ramp from full speed is under a second


def at_rest(st: Status) -> bool:
    """The controlled stop is over: a fault latched, the arm ramped to rest and held (or the drives disabled)."""
    return st.fault is not None and st.mode not in (Mode.MOVING, Mode.STOPPING)


class LockstepPlant(Protocol):
    def at(self, t: float) -> None:
        """The plant's time is now t (s): a frame read now shows the world at t."""

    def step(self, t: float) -> None:
        """Answer the control cycle just run, at cell time t (s)."""


class RealTime:
    """The cell in real time: `step()` once a period from one thread (the cell's); the loop and perception
    run on theirs."""

    def __init__(self, cell: Cell) -> None:
        self.cell = cell
        self.cycle, self.book, self.loop = cell.cycle, cell.book, cell.loop
        self.period = cell.period
        # With the loop at real-time priority, the cell's other threads get a larger share of a busy CPU: one
        # that another process preempts while it holds the GIL would hold the loop off until it runs again.
        self._boost = cell.control.realtime_priority > 0
        self._boosted: int | None = None  # the thread that step() boosted
        self._camera_fault = False
        self._last_cycle = -1
        try:
            self.perception = PerceptionThread(cell.parts.source, cell.pipeline, cell.sink, boost=self._boost)
            self.loop.start()
            self.loop.enable()
            try:
                self.loop.wait_for(lambda st: st.mode is Mode.HOLDING, cell.control.enable_timeout + 1.0)
            except (TimeoutError, ControlError) as e:
                raise StartError(f"drives: {e}") from None
            log.info("drives enabled and holding")
            self.perception.start()
        except BaseException:
            self.close()
            raise
        self.t = time.monotonic()

    def healthy(self) -> bool:
        """The control thread is alive and has cycled since the last call (the notify thread's, every ≥ 0.25 s).
        A perception that failed is the controlled stop's to handle (step()), not the watchdog's."""
        cycle = self.loop.status.cycle
        ok = self.loop.died is None and cycle != self._last_cycle
        self._last_cycle = cycle
        return ok

    def step(self) -> None:
        if self._boost and self._boosted is None:
            self._boosted = threading.get_ident()
            boost("cell")
        self.loop.host_alive()  # the stream's host watchdog: a cell thread that stops here stops the arm
        now = time.monotonic()
        if self.perception.error and not self._camera_fault:
            self._camera_fault = True
            self.loop.request_stop(self.perception.error)  # blind: the arm must not go on
        for got in self.perception.take():
            self.cell.observe(got)
        self.cell.step(now)
        self.t = now + self.period

    def safe_stop(self, reason: str) -> Status:
        """After a failure of the cell's own code: the controlled stop with `reason` (the arm ramped to rest and
        held, the valves safe), waited for; the status it ended in. The loop stops by itself."""
        self.loop.request_stop(reason)
        try:
            return self.loop.wait_for(at_rest, SAFE_STOP_S)
        except (TimeoutError, ControlError) as e:
            log.error("controlled stop: %s (the drives' own watch takes over when the loop ends)", e)
            return self.loop.status

    def run_until(self, done: Callable[[], bool], limit_s: float) -> bool:
        """Step at the control period until done() (True) or limit_s of wall time (False)."""
        end = time.monotonic() + limit_s
        next_at = time.monotonic()
        while time.monotonic() < end:
            self.step()
            if done():
                return True
            next_at = max(next_at + self.period, time.monotonic() - self.period)
            time.sleep(max(0.0, next_at - time.monotonic()))
        return False

    def close(self) -> None:
        try:
            if hasattr(self, "perception"):
                self.perception.close()
        finally:
            try:
                self.cell.close()
            finally:
                self.cell.parts.close()
                if self._boosted == threading.get_ident():
                    boost("cell", 0)


class Lockstep:
    """The cell on a simulated clock (the plant's ManualClock), one control period per `step()`."""

    def __init__(self, cell: Cell, plant: LockstepPlant, frame_rate: float, latency: float) -> None:
        self.cell, self.plant = cell, plant
        if not isinstance(cell.parts.clock, ManualClock):
            self.close()
            raise ValueError("lockstep needs the plant's simulated clock (a ManualClock)")
        self.cycle, self.book, self.loop = cell.cycle, cell.book, cell.loop
        self.clock: ManualClock = cell.parts.clock
        self.period = cell.period
        self.frame_period, self.latency = 1.0 / frame_rate, latency
        self.t = 0.0
        self._next_frame = 0.0
        self._pending: list[tuple[float, Frame]] = []
        try:
            self.loop.enable()
            if not self._until(lambda: self.loop.status.mode is Mode.HOLDING, cell.control.enable_timeout + 1.0,
                               advance_time=False):
                st = self.loop.status
                raise StartError(f"drives: still {st.mode.value} after enabling (fault: {st.fault})")
        except BaseException:
            self.close()
            raise

    def healthy(self) -> bool:
        return True

    def _cycle(self, t: float) -> None:
        self.loop.step()
        self.plant.step(t)
        self.clock.advance(self.loop.period_ns)

    def _until(self, cond: Callable[[], bool], limit_s: float, advance_time: bool = True) -> bool:
        for _ in range(max(1, round(limit_s / self.period))):
            if cond():
                return True
            if advance_time:
                self.step()
            else:  # before the cell's time starts: the loop and the plant only
                self._cycle(self.t)
        return cond()

    def step(self) -> None:
        t = self.t
        self.plant.at(t)
        if t >= self._next_frame:
            frame = self.cell.parts.source.read()
            self.cell.sink.frame(frame)
            self._pending.append((t + self.latency, frame))
            self._next_frame += self.frame_period
        while self._pending and self._pending[0][0] <= t:
            _, frame = self._pending.pop(0)
            self.cell.observe(self.cell.pipeline.process(frame))
        self._cycle(t)
        self.loop.host_alive()
        self.cell.step(t)
        self.t = round(t + self.period, 9)

    def run_until(self, done: Callable[[], bool], limit_s: float) -> bool:
        """Step until done() (True) or limit_s of cell time (False)."""
        return self._until(done, limit_s)

    def safe_stop(self, reason: str) -> Status:
        """After a failure of the cell's own code: the controlled stop with `reason`, the loop and the plant
        stepped (not the cycle, which failed) until the arm is at rest with the valves safe; its status."""
        self.loop.request_stop(reason)
        for k in range(round(SAFE_STOP_S / self.period)):
            self._cycle(self.t)  # at least a few: the safe outputs must reach the I/O node
            self.t = round(self.t + self.period, 9)
            if k >= 2 and at_rest(self.loop.status):
                break
        return self.loop.status

    def close(self) -> None:
        try:
            self.cell.close()
        finally:
            self.cell.parts.close()
