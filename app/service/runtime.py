"""The service's main loop: the cell stepped at its control period, operator commands between steps, the
systemd watchdog fed only while the loop steps, and a stop on SIGTERM that leaves the arm at rest.

Threads: the main thread steps the cell (and is the only one that touches the cycle); the control socket's
threads hand commands to it through a queue and read the status it publishes; the notify thread pings the
watchdog when the last step is recent and tells systemd the status. A loop that hangs stops the pings, and
systemd restarts the service; the drives do not wait for that: they stop by their own heartbeat watch.
"""

from __future__ import annotations

import json
import logging
import queue
import signal
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict
from typing import Any, Protocol

from app.cell.cycle import FAULT, HOMING, IDLE, PAUSED, RUNNING, STOPPING, Cycle
from app.cell.traybook import EMPTY, FAILED, PLANTED, UNKNOWN, TrayBook, TrayFull
from app.control.loop import Mode, Status
from app.control.stream import SetpointStream
from app.record.sink import Sink
from app.service import operator
from app.service.ctlsocket import COMMANDS
from app.service.notify import Notifier, watchdog_interval
from app.service.settings import ServiceSettings

log = logging.getLogger("service")

HANG_COMMAND = "sim-hang-loop"  # sim only, not offered by ctl: makes the loop hang, for the watchdog's test
COMMAND_TIMEOUT = 2.0  # s the control socket waits for the loop to take a command
ABORT_TIMEOUT = 5.0  # s for the controlled stop of an aborted cutting
MAX_LAG = 0.2  # s behind the wall clock before a lockstep cell stops trying to catch up (it slips instead)
RATE_WINDOW = 2.0  # s of wall time over which a lockstep cell's speed against real time is measured
AT_REST = ("none", "wait", "released")  # phases in which the arm is not working on a cutting
EVENTS = 30  # the last events the status carries
DERIVED_S = 0.2  # s between recomputations of the operator's figures and the tracks in the status


class ServedCell(Protocol):
    """What the service steps: the assembled cell under its real-time scheduler (app.cell.schedule.RealTime),
    on the line's parts or the twin's."""

    cycle: Cycle
    book: TrayBook
    loop: SetpointStream
    t: float  # the cell's time of the next step (s, the monotonic clock)

    def step(self) -> None: ...

    def healthy(self) -> bool: ...

    def close(self) -> None: ...

    def safe_stop(self, reason: str) -> Status: ...


class Service:
    def __init__(self, cell: ServedCell, settings: ServiceSettings, sink: Sink,
                 notifier: Notifier | None = None) -> None:
        self.cell, self.loop, self.settings, self.sink = cell, cell.loop, settings, sink
        self.sim = settings.mode == "sim"
        self.notifier = notifier or Notifier()
        self._commands: queue.SimpleQueue[tuple[str, dict, threading.Event]] = queue.SimpleQueue()
        self._stop_requested = threading.Event()
        self._hang = threading.Event()
        self._done = threading.Event()
        self._last_step = time.monotonic()
        self._stop_phase: str | None = None
        self._stop_deadline = 0.0
        self._reset_pending = False
        self._measured: float | None = None  # the cell's time per wall time over the last window
        self._recorded = len(cell.cycle.records)
        self._snapshot: dict[str, Any] = {}
        self._events: deque[dict[str, Any]] = deque(maxlen=EVENTS)
        self._derived_key: tuple | None = None
        self._derived_at = 0.0
        self._derived_cache: dict[str, Any] = {}
        self._figures_key: tuple | None = None
        self._figures_cache: dict[str, Any] | None = None
        self._event_seq = 0
        self._last_fault: str | None = None
        self._last_state = cell.cycle.state
        # Figures: the shift is this process's life, the tray is since the book's tray last changed.
        self._tray_id, self._tray_from = cell.book.tray_id, len(cell.cycle.records)
        self._rejected_at_tray = set(cell.cycle.zone.rejected)  # graded out before this tray
        self._rejected_told: set[int] = set(cell.cycle.zone.rejected)  # graded out, in the events
        inner = getattr(cell, "cell", None)
        self._nodes = tuple(inner.control.bus.nodes) if inner is not None else ()
        self._cfg = inner.cfg if inner is not None else None
        # The operator's way in: a socket whose accept thread died makes the service unhealthy (set by serve).
        self.socket_alive: Callable[[], bool] = lambda: True
        self._publish()

    # ---- any thread ------------------------------------------------------------------------------

    def request_stop(self) -> None:
        self._stop_requested.set()

    def handle(self, req: dict[str, Any]) -> dict[str, Any]:
        """A control-socket request (on the socket's thread)."""
        cmd = req["cmd"]
        if cmd == "status":
            snap = dict(self._snapshot)
            snap["age_s"] = round(time.monotonic() - snap.pop("_at"), 3)
            return {"ok": True, "status": snap}
        if cmd == HANG_COMMAND and self.sim:
            self._hang.set()
            return {"ok": True, "note": "the control loop hangs from its next step"}
        if cmd not in COMMANDS:
            return {"ok": False, "error": f"unknown command {cmd!r}; one of {', '.join(COMMANDS)}"}
        reply: dict[str, Any] = {}
        taken = threading.Event()
        self._commands.put((cmd, reply, taken))
        if not taken.wait(COMMAND_TIMEOUT):
            return {"ok": False, "error": f"{cmd}: the control loop did not take it within {COMMAND_TIMEOUT:g} s "
                                          "(stuck? journalctl -u cuttage)"}
        return reply

    def status_line(self) -> str:
        s = self._snapshot
        tray = s["tray"]
        parts = [s["state"] + (f" ({s['phase']})" if s["state"] in (RUNNING, PAUSED, STOPPING) else ""),
                 f"tray {tray['id']}: {tray['planted']}/{tray['cells']} planted"]
        if s["waiting"]:
            parts.append(s["waiting"])
        if s["control"]["fault"]:
            parts.append(f"fault: {s['control']['fault']}")
        if self.sim:
            rate = s["real_time"]
            parts.append("sim" if rate is None or rate >= 0.97 else
                         f"sim slower than real time ({100 * rate:.0f} %), running as fast as it can")
        if s["stopping"]:
            parts.append("stopping")
        return "; ".join(parts)

    # ---- the main thread -------------------------------------------------------------------------

    def run(self) -> int:
        """Step the cell until SIGTERM/SIGINT and a safe stop; the exit code (0 after an orderly stop)."""
        if threading.current_thread() is threading.main_thread():  # embedded elsewhere: request_stop() stops it
            for sig in (signal.SIGTERM, signal.SIGINT):
                signal.signal(sig, lambda *_: self._stop_requested.set())
        notify = threading.Thread(target=self._notify_loop, name="notify", daemon=True)
        notify.start()
        self.notifier.ready(self.status_line())
        log.info("ready: %s", self.status_line())
        code = 0
        wall0, t0 = time.monotonic(), self.cell.t
        mark_wall, mark_t = wall0, t0
        try:
            while True:
                if self._hang.is_set():
                    log.warning("sim: the control loop hangs now (test command): no more watchdog pings")
                    while True:
                        time.sleep(3600)
                self._take_commands()
                if self._stop_requested.is_set() and self._stop_phase is None:
                    self._begin_stop()
                if self._stop_phase is not None and self._stopped():
                    break
                self.cell.step()
                self._last_step = now = time.monotonic()
                self._after_step()
                if now - mark_wall >= RATE_WINDOW:
                    self._measured = (self.cell.t - mark_t) / (now - mark_wall)
                    mark_wall, mark_t = now, self.cell.t
                # Paced to the wall clock: the real-time cell's t is the monotonic clock's, the lockstep twin's its
                # simulated time; a late step is not made up with a burst of short ones.
                ahead = wall0 + (self.cell.t - t0) - now
                if ahead > 0:
                    time.sleep(ahead)
                elif ahead < -MAX_LAG:
                    wall0 -= ahead
        except Exception as e:
            log.exception("the cell loop failed; controlled stop")
            # The arm ramped to rest and held, the valves safe, waited for (in lockstep the loop is stepped).
            self.cell.safe_stop(f"the cell loop failed: {type(e).__name__}: {e}")
            code = 1
        finally:
            self._shutdown(notify)
        return code

    def _take_commands(self) -> None:
        while True:
            try:
                cmd, reply, taken = self._commands.get_nowait()
            except queue.Empty:
                return
            try:
                reply.update(self._command(cmd))
            finally:
                self._publish()
                taken.set()

    def _refusal(self, cmd: str) -> str | None:
        """Why the cell would refuse `cmd` now, or None where it would take it: the one rule of each command,
        for ctl, the panel and the status's `allowed` alike."""
        c, st = self.cell.cycle, self.loop.status
        if cmd == "start":
            if c.state == FAULT or st.fault is not None:
                return f"the cell is faulted ({st.fault or 'see status'}); reset first"
            if c.state != IDLE:
                return f"the cell is {c.state}; start applies when idle"
        elif cmd == "pause":
            if c.state != RUNNING:
                return f"the cell is {c.state}; pause applies when running"
        elif cmd == "resume":
            if c.state != PAUSED:
                return f"the cell is {c.state}; resume applies when paused"
        elif cmd == "stop":
            if c.state not in (RUNNING, PAUSED, HOMING):
                return f"the cell is {c.state}; nothing to stop"
        elif cmd == "reset":
            if c.state != FAULT and st.fault is None:
                return f"the cell is {c.state}; reset applies after a fault"
        elif cmd == "tray-replaced":
            if not (c.phase in AT_REST and (c.state in (IDLE, FAULT, PAUSED) or c.book.full)):
                return (f"the cell is paused mid-cutting ({c.phase}); it pauses between cuttings: wait until it "
                        "has finished this one, then replace the tray" if c.state == PAUSED else
                        f"the cell is {c.state} ({c.phase}); pause it first, then replace the tray")
        return None

    def _command(self, cmd: str) -> dict[str, Any]:
        c = self.cell.cycle
        if self._stop_phase is not None:
            return {"ok": False, "error": f"{cmd}: the service is stopping"}
        refuse = self._refusal(cmd)
        if refuse is not None:
            log.info("operator: %s refused: %s", cmd, refuse)
            self._event("refused", f"{cmd} refused: {refuse}")
            return {"ok": False, "error": f"{cmd}: {refuse}"}
        if cmd == "start":
            c.start(self.cell.t)
        elif cmd == "pause":
            c.pause()
        elif cmd == "resume":
            c.resume()
        elif cmd == "stop":
            c.stop()
        elif cmd == "reset":
            log.info("operator: reset of %s", self.loop.status.fault)
            self.loop.reset()
            self._reset_pending = True
        elif cmd == "tray-replaced":
            c.tray_replaced()
        log.info("operator: %s", cmd)
        self._event("operator", cmd)
        return {"ok": True, "state": c.state}

    def _event(self, kind: str, text: str) -> None:
        self._event_seq += 1
        self._events.append({"seq": self._event_seq, "t": round(self.cell.t, 3), "at": time.strftime("%H:%M:%S"),
                             "kind": kind, "text": text})

    def _after_step(self) -> None:
        c = self.cell.cycle
        if self._reset_pending and self.loop.status.mode is Mode.HOLDING and self.loop.status.fault is None:
            c.reset()
            self._reset_pending = c.state == FAULT
        for rec in c.records[self._recorded:]:
            where = f"cell {rec.cell} of tray {c.book.tray_id}" if rec.cell is not None else "no cell"
            log.info("cutting (track %d): %s, %s", rec.track, rec.outcome, where)
            cell_no = f"cell {rec.cell + 1} of tray {c.book.tray_id}" if rec.cell is not None else "no cell"
            self._event("cutting", f"cutting {rec.track}: {rec.outcome}, {cell_no}")  # cells counted from 1
        self._recorded = len(c.records)
        for ident, why in c.zone.rejected.items():
            if ident not in self._rejected_told:
                self._rejected_told.add(ident)
                self._event("graded", f"cutting {ident} graded out: {why}, into the reject bin")
        fault = self.loop.status.fault
        text = None if fault is None else str(fault)
        if text != self._last_fault:
            self._last_fault = text
            if fault is not None:
                self._event("fault", operator.fault_advice(fault, self._nodes))
            else:
                self._event("operator", "fault cleared")
        if c.state != self._last_state:
            self._last_state = c.state
            self._event("state", f"cell {c.state}")
        self._publish()

    def _rate(self) -> float | None:
        """The sim's speed against real time over the last window (a lockstep twin may fall behind)."""
        return self._measured if self.sim else None

    def _publish(self) -> None:
        c, st, book = self.cell.cycle, self.loop.status, self.cell.book
        try:
            next_cell: int | None = book.next_empty()
        except TrayFull:
            next_cell = None
        if book.tray_id != self._tray_id:
            self._tray_id, self._tray_from = book.tray_id, len(c.records)
            self._rejected_at_tray = set(c.zone.rejected)
            self._event("operator", f"tray {book.tray_id}")
        self._snapshot = {
            "mode": self.settings.mode, "state": c.state, "phase": c.phase, "waiting": c.waiting,
            "t": round(self.cell.t, 3), "real_time": None if (rate := self._rate()) is None else round(rate, 3),
            "control": {"mode": st.mode.value, "fault": None if st.fault is None else str(st.fault),
                        "valves": asdict(st.valves)},
            "tray": {"id": book.tray_id, "cells": book.cells, "planted": book.count(PLANTED),
                     "failed": book.count(FAILED), "unknown": book.count(UNKNOWN), "empty": book.count(EMPTY),
                     "next_cell": next_cell, "rows": self._cfg.tray.rows if self._cfg else None,
                     "cols": self._cfg.tray.cols if self._cfg else None, "map": list(book.state)},
            "cuttings": {"handled": len({r.track for r in c.records}),  # a miss gone for again counts once
                         "planted": sum(r.outcome == "planted" for r in c.records),
                         "rejected": len(c.zone.rejected)},
            **self._derived(c, st),
            "events": list(self._events),
            "stopping": self._stop_phase is not None,
            "_at": time.monotonic(),
        }

    def _derived(self, c: Cycle, st: Status) -> dict[str, Any]:
        """What the operator's view derives from the cycle, recomputed when a cutting ends or a fault changes,
        else at most every DERIVED_S: the loop's step must not pay for it 250 times a second."""
        now = time.monotonic()
        key = (len(c.records), len(c.zone.rejected), self._tray_from, c.state, c.phase, c.next_target, st.fault is None,
               c.book.full, self._stop_phase)
        if key == self._derived_key and now - self._derived_at < DERIVED_S:
            return self._derived_cache
        tracks = c.tracker.tracks() if c.tracker is not None else []
        cur = c.in_hand
        self._derived_key, self._derived_at = key, now
        self._derived_cache = {
            "fault_advice": operator.fault_advice(st.fault, self._nodes),
            # The commands the cell would take now (the panel enables its buttons by them).
            "allowed": [] if self._stop_phase is not None else
                       [k for k in COMMANDS if k != "status" and self._refusal(k) is None],
            # The cutting in the jaws (or on its way to them), the next target, what the tracker holds.
            "hand": None if cur is None else {"track": cur.track, "cell": cur.cell},
            "target_track": c.next_target,
            "tracks": [{"id": int(t.ident), "x": round(float(t.xy[0]), 4), "y": round(float(t.xy[1]), 4),
                        "z": round(float(t.z), 4), "confirmed": bool(t.confirmed)} for t in tracks],
            "figures": self._figures(c),
        }
        return self._derived_cache

    def _figures(self, c: Cycle) -> dict[str, Any] | None:
        """This tray's and this shift's figures, recomputed only as cuttings end (they walk the shift's records)."""
        if self._cfg is None:
            return None
        key = (len(c.records), len(c.zone.rejected), self._tray_from)
        if key != self._figures_key:
            self._figures_key = key
            self._figures_cache = {
                "tray": operator.figures(c.records[self._tray_from:], [why for k, why in c.zone.rejected.items()
                                                                        if k not in self._rejected_at_tray],
                                         self._cfg),
                "shift": operator.figures(c.records, list(c.zone.rejected.values()), self._cfg)}
        return self._figures_cache

    def _begin_stop(self) -> None:
        c = self.cell.cycle
        self._stop_phase = "finish"
        self._stop_deadline = time.monotonic() + self.settings.stop_timeout
        if c.state in (RUNNING, PAUSED, HOMING):
            c.stop()
            log.info("SIGTERM: stopping after the current cutting (at most %.0f s)", self.settings.stop_timeout)
        else:
            log.info("SIGTERM: stopping (the cell is %s)", c.state)
        self._publish()
        self.notifier.stopping(self.status_line())

    def _stopped(self) -> bool:
        """True once the arm is at rest for good: the cycle idle (or faulted) and the loop not moving."""
        c, st = self.cell.cycle, self.loop.status
        moving = st.mode in (Mode.MOVING, Mode.STOPPING, Mode.ENABLING)
        if self._stop_phase == "finish":
            # The cycle's last valve commands reach the outputs a loop cycle later: wait for them too.
            if c.state in (IDLE, FAULT) and not moving and st.valves == st.valves.safe():
                return True
            if time.monotonic() > self._stop_deadline:
                log.warning("stop: the current cutting (%s) did not finish within %.0f s: aborting it with a "
                            "controlled stop", c.phase, self.settings.stop_timeout)
                self.loop.request_stop("service stopping: the current cutting aborted")
                self._stop_phase, self._stop_deadline = "abort", time.monotonic() + ABORT_TIMEOUT
            return False
        if st.mode not in (Mode.MOVING, Mode.STOPPING) and c.state == FAULT:
            return True
        if time.monotonic() > self._stop_deadline:
            log.error("stop: the controlled stop did not end within %.0f s; the drives' own quick stop takes over",
                      ABORT_TIMEOUT)
            return True
        return False

    def _shutdown(self, notify: threading.Thread) -> None:
        book = self.cell.book
        try:
            self.cell.close()
        finally:
            st = self.loop.status  # what the outputs are now, after the stop
            try:
                self.sink.close()
                log.info("recording closed")
            finally:
                self._done.set()
                notify.join(2.0)
                self.notifier.close()
        valves = asdict(st.valves)
        log.info("stopped %s", json.dumps({
            "state": self.cell.cycle.state, "valves": valves,
            "valves_safe": not valves["cylinder_extended"] and not valves["belt_running"],
            "tray": {"id": book.tray_id, "planted": book.count(PLANTED), "unknown": book.count(UNKNOWN)}}))

    def _notify_loop(self) -> None:
        interval = watchdog_interval()
        # Pinging four times per timeout keeps every gap under half of it; health is a step within half.
        every = min(1.0, interval / 4) if interval else 1.0
        window = interval / 2 if interval else None
        last_status = ""
        stalled = False
        while not self._done.wait(every):
            if window is not None:
                age = time.monotonic() - self._last_step
                if age < window and self.cell.healthy() and self.socket_alive():
                    self.notifier.watchdog()
                    stalled = False
                elif not stalled:
                    log.error("the control loop has not stepped for %.1f s: no watchdog ping "
                              "(systemd restarts the service)", age)
                    stalled = True
            text = self.status_line()
            if text != last_status:
                self.notifier.status(text)
                last_status = text
