"""The sticking cycle: a state machine over tracks, tray book, planner and the arm.

States: idle → homing → running ⇄ paused, stopping → idle, and fault (from anywhere; `reset` clears it).
Commands: start, pause, resume, stop, reset, tray_replaced. The cell is stepped (`step(now)`) by whoever
owns time: a thread in the real cell, the simulator's scheduler in the twin, so both run the same code.

The target choice is app.cell.targets, the transfer's ranking and planning app.cell.transfer, both over
app.cell.motion (IK, clear checks, plans that stay clear); this module is the state machine.

Running, per cutting: approach (from where the last insertion ended, through a retract point and a point
above the target, down to the grasp pose where the cutting will be when the gripper arrives, the jaws closing
on the way down so that they meet the stem as the tool arrives), transfer (through a lift point and a point
above the tray cell, down to the insertion pose at the stem length this cutting was seen to have, turned about
the vertical as gets it there soonest), push, release — and straight on to the next cutting. There is no
return to zero: the next target and its approach are computed while the current cutting is carried to the tray,
and the transfer's candidate turns while the arm goes for the cutting; at the grasp only the transfer itself is
planned. Jaws that close on
nothing open and rise straight up, and the cutting, perhaps pushed aside, is gone for again once the
tracker has found it afresh.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import asdict
from typing import Protocol

import numpy as np

from app.cell.beltvalve import BeltValve
from app.cell.grading import Grader, GradingConfig
from app.cell.ledger import ZoneLedger
from app.cell.motion import Motion
from app.cell.targets import Choice, Targets
from app.cell.transfer import Ranked, Transfers
from app.cell.traybook import RESERVED, TrayBook, TrayFull
from app.cell.values import CuttingRecord, CycleConfig, GripperConfig
from app.config import CellConfig
from app.errors import PlanningError
from app.kinematics.fk import fk
from app.kinematics.model import ArmModel
from app.names import Named
from app.perception.belt import BeltTimeline
from app.perception.tracker import TrackState
from app.planning import planner
from app.planning.collision import CellGeometry
from app.planning.trajectory import JointTrajectory
from app.record.sink import NullSink, Sink

log = logging.getLogger("cell")

# The target choice's refusals that more frames may take back (app.cell.targets): a cutting refused so is worth
# the belt holding it; one refused for where it lies or how to get there is not.
UNCERTAIN = ("uncertain", "not confirmed", "no stem end seen")

# m: the stem below the closed jaws, measured from the tool, may differ this much from the length measured on the
# belt; more is a cut end confused, and the measured length stands
HANGING_TOLERANCE = 0.005


class CellState(Named):
    IDLE = "idle"
    HOMING = "homing"
    RUNNING = "running"
    PAUSED = "paused"
    STOPPING = "stopping"
    FAULT = "fault"


class Phase(Named):
    """Where the cycle is with the current cutting."""

    NONE = "none"
    HOMING = "homing"
    WAIT = "wait"  # for a target
    APPROACH = "approach"
    CLOSING = "closing"
    TRANSFER = "transfer"
    PUSHING = "pushing"
    OPENING = "opening"
    RELEASED = "released"


IDLE, HOMING, RUNNING, PAUSED, STOPPING, FAULT = (CellState.IDLE, CellState.HOMING, CellState.RUNNING,
                                                  CellState.PAUSED, CellState.STOPPING, CellState.FAULT)



class Arm(Protocol):
    """What the cycle needs of the control loop (the only writer to the bus)."""

    def play(self, traj: JointTrajectory) -> None:
        """Start streaming `traj` now; it must start where the arm stands."""

    def busy(self) -> bool:
        """A trajectory is still playing."""

    def joints(self) -> np.ndarray:
        """Measured joint positions (rad)."""

    def set_valve(self, name: str, on: bool) -> None:
        """'gripper' (on = closed), 'push' (on = extended), 'belt' (on = running)."""

    def gripper_closed_empty(self) -> bool | None:
        """The jaws' closed-on-nothing switch, where fitted (None where not)."""

    def stop(self, cause: str) -> None:
        """The controlled stop with `cause` (the arm ramped to rest and held, the valves safe: the jaws keep
        what they hold); nothing more where the arm has faulted already."""

    def fault(self) -> str | None:
        """The latched fault's cause, or None."""


class Tracks(Protocol):
    belt: BeltTimeline  # the belt's commands: the cycle's to send, the tracks' to move by

    def tracks(self) -> list[TrackState]: ...

    def predict(self, ident: int, stamp: float, belt: BeltTimeline | None = None) -> TrackState: ...

    def retire(self, ident: int) -> list[int]: ...

    def disturb(self, ident: int, at: float) -> None: ...

    def cut_end(self, ident: int, stamp: float) -> np.ndarray | None: ...


class Cycle:
    def __init__(self, cfg: CellConfig, model: ArmModel, arm: Arm, tracks: Tracks, book: TrayBook,
                 cc: CycleConfig | None = None, sink: Sink | None = None,
                 geometry: CellGeometry | None = None, grading: GradingConfig | None = None,
                 model_period: float = 0.004) -> None:
        self.cfg, self.model, self.arm, self.tracker, self.book = cfg, model, arm, tracks, book
        self.cc = cc or CycleConfig()
        self.geometry = geometry or CellGeometry(cfg, model)
        self.motion = Motion(model, self.geometry, self.cc.method)
        self.gripper = GripperConfig.from_config(cfg)
        self.grader = Grader(grading or GradingConfig.from_config(cfg), self.gripper, self.cc.max_length_sigma)
        self.targets = Targets(cfg, self.cc, self.motion, tracks, self.grader, model_period)
        alive = getattr(arm, "alive", None)  # the stream's host watchdog, called in to as each plan starts
        if callable(alive):
            for m in (self.motion, *self.targets.ride_motions):
                m.alive = alive
        self.model_period = model_period  # the stepping period: a precomputed plan must start within half of it
        # The belt's commands, shared with the tracks; a cycle that only plans transfers has no tracks.
        belt = tracks.belt if tracks is not None else BeltTimeline(0.0, running=True)
        self.valve = BeltValve(belt, arm, model_period, self.cc.hold_s)
        self._closed_at = math.nan  # when the closing jaws met the current cutting
        self._close_at = math.nan  # when the gripper's valve is told to close on it (close_s before the meet)
        self._playing: JointTrajectory | None = None  # the trajectory played last, and when
        self._played_at = math.nan
        self._queued: JointTrajectory | None = None  # to play once the one playing has ended
        self.transfers = Transfers(cfg, self.cc, self.motion)
        self.sink = sink or NullSink()
        self.zone = ZoneLedger(cfg, self.grader, self.targets, self.sink)
        self._now = 0.0
        self._state = IDLE
        self.fault: str | None = None  # the cause of the fault the cycle is in
        self.phase = Phase.NONE
        self.records: list[CuttingRecord] = []
        self._deadline = 0.0
        self._next: Choice | None = None
        self._cur: CuttingRecord | None = None
        self._taken: set[int] = set()
        self._attempts: dict[int, int] = {}
        self._retry_at = 0.0
        self._fresh_lead = self.cc.plan_compute_s
        self._next_fresh = False
        self._cur_lb_from: np.ndarray | None = None
        # The transfer's candidates, ranked while the arm goes for the cutting: for (cell, alpha, stem length).
        self._ranked: Ranked | None = None
        self._risen = 0.0  # m above the grasp the approach playing ends (a lift-off on the move): the transfer's start
        self.waiting = ""

    @property
    def state(self) -> str:
        return self._state

    @property
    def belt(self) -> BeltTimeline:
        """The belt's commands (its valve's timeline, shared with the tracks)."""
        return self.valve.belt

    @property
    def in_hand(self) -> CuttingRecord | None:
        """The cutting the arm works on, from the approach to its release; None between cuttings."""
        return self._cur if self.phase not in (Phase.NONE, Phase.HOMING, Phase.WAIT, Phase.RELEASED) else None

    @property
    def next_target(self) -> int | None:
        """The track chosen as the next target, if one is."""
        return None if self._next is None else int(self._next.track.ident)

    @state.setter
    def state(self, new: str) -> None:
        if new != self._state:
            self._state = new
            self.sink.state(self._now, new)

    # Operator commands.
    def start(self, now: float) -> None:
        if self.state == IDLE:
            self._now = now
            try:
                home = self.motion.plan_to(self.arm.joints(), self.model.home)
            except PlanningError as e:
                self._fault(now, f"no clear way home: {e}")
                return
            # The jaws open and the cylinder in, whatever a fault left them at (a cutting held through a fault is
            # the operator's to take out before the reset, README "Faults").
            self.arm.set_valve("gripper", False)
            self.arm.set_valve("push", False)
            self.state, self.phase = HOMING, Phase.HOMING
            self._go(home, now)
            # The belt from the first step on: its valve is told there, as every switch is (app.cell.beltvalve).
            self.belt.command(now + self.model_period, True)
            log.info("start: homing")

    def pause(self) -> None:
        if self.state == RUNNING:
            self.state = PAUSED
            log.info("pausing after the current cutting")

    def resume(self) -> None:
        if self.state == PAUSED:
            self.state = RUNNING
            log.info("resumed")

    def stop(self) -> None:
        if self.state in (RUNNING, PAUSED, HOMING):
            self.state = STOPPING
            log.info("stopping after the current cutting")

    def reset(self) -> None:
        if self.state == FAULT and self.arm.fault() is None:
            self.state, self.fault = IDLE, None
            log.info("reset")

    def tray_replaced(self) -> None:
        self.book.replace_tray()
        log.info("tray replaced: tray %d", self.book.tray_id)

    def choose(self, now: float, q_from: np.ndarray, t_leave: float, bend: bool = False) -> Choice | None:
        """The next target and its approach, leaving q_from at t_leave (app.cell.targets), among the tracks
        not gone for yet; `bend`: its path bent as gets there soonest (a choice made while the arm is busy)."""
        return self.targets.choose(now, q_from, t_leave, self._taken, bend)

    def transfer(self, q: np.ndarray, cell: int, stem_length: float
                 ) -> tuple[JointTrajectory, float, float, float] | None:
        """The fastest clear transfer from q into tray cell `cell` (app.cell.transfer): (trajectory, compute s,
        inclination, turn), or None; the ranking made while the arm went for this cutting is used when it fits."""
        return self.transfers.plan(q, cell, stem_length, self._ranked, self._risen)

    def _go(self, traj: JointTrajectory, now: float) -> None:
        """Play traj now, or once the trajectory playing has ended (it ends where traj starts)."""
        if self.arm.busy():
            self._queued = traj
            return
        if traj.duration > 0:  # already there: nothing to stream
            self.arm.play(traj)
        self._playing, self._played_at = traj, now

    def _ends_at(self) -> float:
        """When the loop takes the last sample of the trajectory playing (a period after its play)."""
        return self._played_at + self.model_period + self._playing.duration if self._playing is not None else -math.inf

    def _playing_at(self, now: float) -> np.ndarray:
        """The joints the trajectory playing commands at the drives at `now` (the loop's next cycle's sample,
        latched at the SYNC after)."""
        return self._playing.sample(now - self._played_at - 2 * self.model_period)[0]

    # The state machine.
    def step(self, now: float) -> None:
        self._now = now
        cause = self.arm.fault()
        if cause and self.state != FAULT:
            self._fault(now, cause)
            return
        if self.state in (IDLE, FAULT):
            return
        try:
            self._advance(now)
        except PlanningError as e:  # a plan the cycle could not make, mid-cycle
            self._fault(now, f"planning: {e}")
        except OSError as e:  # the tray book could not be written (app.files: the previous book stands)
            self._fault(now, f"the tray book could not be written: {e}")

    def _fault(self, now: float, cause: str) -> None:
        """Every fault ends here, the arm's (latched by the control loop) and the cycle's own: the controlled stop
        (the arm ramped to rest and held; the belt stopped, the cylinder retracted; the jaws keep what they hold),
        the cutting in hand recorded with the cause and its tray cell given back where nothing went into it,
        and nothing left for reset() or the next cutting to trip on."""
        self.arm.stop(cause)
        self.valve.halted(now)
        rec = self._cur
        if rec is not None:
            rec.fault, rec.t_end = cause, now
            rec.outcome = rec.outcome or "fault"
            try:  # the book first: whoever sees the fault (the operator's status, another thread) sees it right
                if rec.cell is not None and self.book.state[rec.cell] == RESERVED:
                    if self.phase in (Phase.PUSHING, Phase.OPENING):  # the cut end went into the medium
                        self.book.finish(rec.cell, False, asdict(rec))
                    else:
                        self.book.release(rec.cell)
            except OSError as e:
                log.error("fault: the tray book could not be written (%s); it is written with its next change", e)
            self.records.append(rec)
            self.sink.cutting(now, asdict(rec))
        self._cur, self._next, self._ranked, self._queued, self._playing = None, None, None, None, None
        self.phase = Phase.NONE
        self._state = FAULT
        self.fault = cause
        self.sink.state(now, FAULT, cause)
        log.error("fault: %s", cause)

    def _advance(self, now: float) -> None:
        self.valve.due(now)
        self.zone.scan(now, self.tracker, self._taken)
        if self.phase == Phase.APPROACH and now >= self._close_at - 0.5 * self.model_period:
            # The valve reaches the I/O node at the loop's next cycle, close_s before the tool meets the cutting:
            # the jaws close as it comes down and meet the stem as it arrives (on a running belt it rides on with it).
            self.arm.set_valve("gripper", True)
            self.phase, self._deadline = Phase.CLOSING, now + self.model_period + self.cc.close_s + self.cc.sense_s
            self._closed_at = now + self.model_period + self.cc.close_s
            return
        if self.phase == Phase.CLOSING and now >= self._deadline:
            self._grasped(now)  # the tool may still ride the belt and lift off
            return
        if self.arm.busy():
            return
        if self._queued is not None:
            traj, self._queued, self._playing = self._queued, None, None
            self._go(traj, now)
            return
        if self.phase == Phase.HOMING:  # homed; a stop while homing ends here too, not in a phase it never leaves
            if self.state == HOMING:
                self.state = RUNNING
                log.info("running")
            self.phase = Phase.WAIT
        if self.phase in (Phase.WAIT, Phase.RELEASED):
            if self.state == PAUSED:  # a pause takes effect between cuttings: the current one is finished
                return
            if self.state == STOPPING:
                self.state, self.phase = IDLE, Phase.NONE
                self.valve.run(now, False)
                log.info("stopped")
                return
            self._start_cutting(now)
        elif self.phase == Phase.TRANSFER:
            if self.arm.gripper_closed_empty():  # the jaws closed on nothing: the cutting fell on the way
                self._cur.outcome = "dropped"
                self.arm.set_valve("gripper", False)
                self.book.release(self._cur.cell)
                self._record(now)
                self.phase = Phase.RELEASED
                return
            self.arm.set_valve("push", True)
            self.phase, self._deadline = Phase.PUSHING, now + self.cc.push_s
        elif self.phase == Phase.PUSHING and now >= self._deadline:
            self.arm.set_valve("gripper", False)
            self.phase, self._deadline = Phase.OPENING, now + self.cc.open_s
        elif self.phase == Phase.OPENING and now >= self._deadline:
            self.arm.set_valve("push", False)
            self._finish(now)

    def grade(self, tracks: list[TrackState]) -> None:
        """Each frame's tracks judged (a replay judges the same frames the same way)."""
        for t in tracks:
            if t.ident not in self._taken:
                self.grader.judge(t, tracks)

    def _start_cutting(self, now: float) -> None:
        q_from = self.arm.joints()
        if self.book.full:
            self.waiting = "tray full: waiting for tray-replaced"
            return
        nxt = self._next
        if nxt is not None:
            lead = nxt.t_leave - now
            if lead > 0.5 * self.model_period:  # planned to leave a little later: the cutting is not there yet
                self.phase, self.waiting = Phase.WAIT, ""
                return
            if lead < -0.5 * self.model_period:
                nxt = None  # planned for an earlier start: the cutting has moved on from where that plan goes
                if self._next_fresh:  # computing took longer than allowed for: allow more from now on
                    self._fresh_lead = min(2 * self._fresh_lead, 0.5)
                    log.warning("planning took longer than %.0f ms; allowing %.0f ms", 1e3 * self._fresh_lead / 2,
                                1e3 * self._fresh_lead)
            elif not self.targets.still_valid(nxt.track, now):
                nxt = None  # the track's yaw has moved since it was planned: plan again
            elif nxt.ride is not None and not _same_belt(nxt.belt, self.belt, now, nxt.ride[1]):
                nxt = None  # the belt was told otherwise since: the ride would not match it
            elif self.targets.drift(nxt, now) > self.cc.max_drift:
                nxt = None  # newer frames put the cutting elsewhere when the jaws meet it: plan again
        self._next = None
        if nxt is None:
            if now >= self._retry_at:
                # A choice made now leaves once it is computed, as on the target device.
                lead = math.ceil(self._fresh_lead / self.model_period - 1e-9) * self.model_period
                self._next = self.choose(now, q_from, now + lead)
                self._next_fresh = True
                # Tracks change only with frames: look again a little later, not every control period.
                self._retry_at = now + 0.1
            self.phase = Phase.WAIT
            self.waiting = "" if self._next is not None else "no target"
            if self._next is None:
                bx = self.cfg.belt.pick_x
                self.valve.idle(now, waiting=any(bx[0] <= t.xy[0] <= bx[1] for t in self.tracker.tracks()
                                                 if t.ident not in self._taken and t.ident not in self.grader.verdict))
            else:
                self.valve.schedule(self._next.belt_stop)
            return
        self.waiting = ""
        t = nxt.track
        try:
            cell = self.book.reserve()
        except TrayFull:
            self.waiting = "tray full: waiting for tray-replaced"
            return
        self._taken.add(t.ident)
        self._cur = CuttingRecord(track=t.ident, cell=cell, t_start=now, target_xyz=nxt.xyz.tolist(),
                                  stem_length=nxt.stem_length, stem_length_sigma=float(t.stem_length_sigma),
                                  plan_s=[nxt.plan_s])
        self._cur_lb_from = q_from
        self._go(nxt.traj, now)
        # The jaws take close_s from the valve to the stem: told that much before the tool is there (never before
        # the approach has begun), they meet the stem as it arrives, and the cell does not stand at the belt for them.
        self._close_at = now + self.model_period + max(nxt.meet - self.cc.close_s, 0.0)
        if nxt.ride is not None:  # the belt's timeline is final until the jaws hold the stem
            self.belt.fixed = nxt.ride[1]
        self._risen = self.cc.lift if nxt.ride is not None else 0.0
        # While the arm goes for it: the turns into its cell, ranked from where the jaws will close.
        t0 = time.perf_counter()
        alpha = self.transfers.alpha[cell]
        self._ranked = ((cell, alpha, nxt.stem_length),
                        self.transfers.rank(nxt.traj.sample(nxt.traj.duration)[0], cell, nxt.stem_length, alpha,
                                            bend=self.targets.quiet(self.belt, now), risen=self._risen))
        self._cur.rank_s = time.perf_counter() - t0
        self.phase = Phase.APPROACH
        self.sink.target(now, {"track": t.ident, "cell": cell, "xyz": nxt.xyz.tolist(), "yaw": float(t.yaw),
                               "arrive_s": now + nxt.traj.duration, "stem_length": nxt.stem_length,
                               # what the choice was made from, for a replay to ask it again
                               "leave_s": nxt.t_leave, "q_from": nxt.q_from.tolist(), "tracks_stamp": t.stamp,
                               "chosen_s": nxt.t_chosen, "bend": nxt.bend,
                               # until when the belt's timeline is final (a grasp on the move), for the replay
                               "ride_until_s": nxt.ride[1] if nxt.ride is not None else None})

    def _grasped(self, now: float) -> None:
        rec = self._cur
        rec.t_grasp, rec.t_meet = now, self._closed_at
        # The newest frame in the tracks when the jaws closed: a replay retires or disturbs the track there too.
        rec.tracks_stamp = max((t.stamp for t in self.tracker.tracks()), default=math.nan)
        # Where the drives put the tool as the jaws met the stem; the transfer leaves from where the trajectory playing
        # ends (riding the belt, it is still lifting off).
        rec.grasp_tool_xyz = fk(self.model, self._playing_at(self._closed_at))[:3, 3].tolist()
        q = self._playing.sample(self._playing.duration)[0] if self._playing is not None else self.arm.joints()
        if self.arm.gripper_closed_empty():
            rec.outcome = "missed"
            self.arm.set_valve("gripper", False)
            self.book.release(rec.cell)
            # Still on the belt, perhaps pushed aside: gone for again once frames have found it, `retries` times.
            self._attempts[rec.track] = self._attempts.get(rec.track, 0) + 1
            if self._attempts[rec.track] <= self.cc.retries:
                self.tracker.disturb(rec.track, rec.t_meet)
                self._taken.discard(rec.track)
                rec.retry = True
            self._record(now)
            self.phase = Phase.RELEASED
            return
        hanging = self._hanging(rec)  # from its track's sightings, before the track is retired
        if hanging is not None:
            rec.stem_length = hanging
        # The cutting is off the belt: one laid where it lay (a belt standing still) is another cutting.
        # Its other petioles (leaf pairs up the stem) rise with it: not cuttings leaving the zone untaken.
        self.zone.gone(self.tracker.retire(rec.track))
        # The arm is ready for the next: the belt brings it (a stop scheduled for this one is taken back).
        self.valve.run(now, True)
        c = self.cc
        found = self.transfer(q, rec.cell, rec.stem_length)
        self._ranked = None
        if found is None:
            self._fault(now, f"no collision-free transfer to tray cell {rec.cell}")
            return
        traj, ps, rec.inclination, rec.turn = found
        rec.plan_s.append(ps)
        q_i = traj.sample(traj.duration)[0]
        q_meet = self._playing_at(self._closed_at)
        rec.lower_bound_s, rec.lower_bound_joint_s = self._lower_bound(self._cur_lb_from, q_meet, q_i)
        busy = self.arm.busy()
        self._go(traj, now)
        self.phase = Phase.TRANSFER
        # While the cutting travels: the next target, planned from the insertion pose onwards.
        # It leaves when the release is done: the push and the opening end on control periods, so a few periods
        # of slack make sure the plan waits for the arm, never the arm for a plan already stale. A transfer that
        # waits for the lift-off is played a period or two after it has ended.
        t_play = self._ends_at() + 2 * self.model_period if busy else now
        self._next = self.choose(now, q_i, t_play + traj.duration + c.push_s + c.open_s + 4 * self.model_period,
                                 bend=True)
        self._next_fresh = False
        if self._next is not None:
            self.valve.schedule(self._next.belt_stop)
        else:
            self._buffer(now)

    def _buffer(self, now: float) -> None:
        """No next target while the arm is busy: the belt is the buffer. It stops where the most downstream cutting
        not yet gone for, nor graded out, would reach the hold point (where the belt holds a target), so that one
        is still in reach when the arm is ready to choose again (app.cell.beltvalve.idle runs it on after hold_s
        if it stays no target)."""
        refused = self.targets.refused  # the reasons frames may yet take back; not where it lies or how to get there
        waiting = [t for t in self.tracker.tracks() if t.confirmed and t.ident not in self._taken
                   and t.ident not in self.grader.verdict and float(t.xy[0]) <= self.cfg.belt.pick_x[1]
                   and refused.get(t.ident, "uncertain").endswith(UNCERTAIN)]
        if not waiting:
            return
        t = max(waiting, key=lambda t: float(t.xy[0]))
        _, stop = self.targets.hold(t, now)
        if stop is not None:
            self.valve.schedule(stop)

    def _hanging(self, rec: CuttingRecord) -> float | None:
        """The stem below the jaws (m): from where the tool is, by the arm's own joints, to where the cut end lay
        when the jaws met it (the stem moves on with the belt no further once they hold it), along the stem.
        The depth follows it one for one; measured from the petiole as seen it would carry the petiole's detection
        error and the grasp's offset along the stem. None (the length as measured stands) where the cut end is not
        known, or where this disagrees with it by more than HANGING_TOLERANCE (another cutting's end)."""
        track = next((t for t in self.tracker.tracks() if t.ident == rec.track), None)
        end = self.tracker.cut_end(rec.track, self._closed_at)
        if track is None or end is None or not math.isfinite(rec.stem_length):
            return None
        d = np.array([math.cos(track.yaw), math.sin(track.yaw)])  # petiole → cut end
        hanging = float((end - np.asarray(rec.grasp_tool_xyz[:2])) @ d)
        return hanging if abs(hanging - rec.stem_length) <= HANGING_TOLERANCE else None

    def _lower_bound(self, q_from: np.ndarray, q_grasp: np.ndarray, q_insert: np.ndarray) -> tuple[float, float]:
        """(with the TCP limit, joints only): per leg the longer of the joints' rest-to-rest time and the TCP's
        straight line between the leg's ends at max_tcp_speed, plus the close, push and open times."""
        m, c = self.model, self.cc
        valves = c.close_s + c.push_s + c.open_s
        joint = tcp = 0.0
        for a, b in ((q_from, q_grasp), (q_grasp, q_insert)):
            t_joint = planner.rest_to_rest_time(a, b, m.max_velocity, m.max_acceleration)
            line = float(np.linalg.norm(fk(m, b)[:3, 3] - fk(m, a)[:3, 3]))
            joint += t_joint
            tcp += max(t_joint, line / m.max_tcp_speed)
        return tcp + valves, joint + valves

    def _finish(self, now: float) -> None:
        rec = self._cur
        rec.outcome = "planted"
        rec.t_insert = now
        rec.insert_tool_xyz = fk(self.model, self.arm.joints())[:3, 3].tolist()
        rec.t_end = now
        self._record(now)
        self.phase = Phase.RELEASED

    def _record(self, now: float) -> None:
        rec = self._cur
        if rec.outcome == "planted":  # the book first: a write that fails leaves the cutting to _fault's record
            self.book.finish(rec.cell, True, asdict(rec))
        self.records.append(rec)
        self.sink.cutting(now, asdict(rec))
        self._cur = None


def _same_belt(planned: BeltTimeline | None, live: BeltTimeline, start: float, end: float) -> bool:
    """The belt travels as planned from start to end (within a millisecond at full speed)."""
    if planned is None:
        return True
    return abs(planned.travel(start, end) - live.travel(start, end)) <= 1e-3
