"""The sticking cycle: a state machine over tracks, tray book, planner and the arm.

States: idle → homing → running ⇄ paused, stopping → idle, and fault (from anywhere; `reset` clears it).
Commands: start, pause, resume, stop, reset, tray_replaced. The cell is stepped (`step(now)`) by whoever
owns time: a thread in the real cell, the simulator's scheduler in the twin, so both run the same code.

The target choice is app.cell.targets, the transfer's ranking and planning app.cell.transfer, both over
app.cell.motion (IK, clear checks, plans that stay clear); this module is the state machine.

Running, per cutting: approach (from where the last insertion ended, through a retract point and a point
above the target, down to the grasp pose where the cutting will be when the gripper arrives), close the
gripper, transfer (through a lift point and a point above the tray cell, down to the insertion pose at the
stem length this cutting was seen to have, turned about the vertical as gets it there soonest), push,
release — and straight on to the next cutting. There is no return to zero: the next target and its
approach are computed while the current cutting is carried to the tray, and the transfer's candidate turns
while the arm goes for the cutting; at the grasp only the transfer itself is planned. Jaws that close on
nothing open and rise straight up, and the cutting, perhaps pushed aside, is gone for again once the
tracker has found it afresh.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import asdict, dataclass, field
from typing import Protocol

import numpy as np

from app.cell.grading import Grader, GradingConfig
from app.cell.motion import Motion
from app.cell.targets import Choice, Targets
from app.cell.transfer import Ranked, Transfers
from app.cell.traybook import RESERVED, TrayBook, TrayFull
from app.config import CellConfig, ConfigError
from app.errors import PlanningError
from app.kinematics.fk import fk
from app.kinematics.model import ArmModel
from app.names import Named
from app.perception.belt import BeltTimeline
from app.perception.tracker import TrackState
from app.planning import planner
from app.planning.collision import CellGeometry
from app.planning.planner import CellPlanner
from app.planning.trajectory import JointTrajectory
from app.record.sink import NullSink, Sink

log = logging.getLogger("cell")

SAME_STEM_LENGTH = 0.09  # m up the stem from a petiole where another petiole is of the same cutting (the tracker's)
# m between the cut ends paired with two petioles on one axis beyond which they are of two cuttings (two tracks of one
# petiole differ by a few mm where one was paired with a root or a leaf's edge)
OTHER_END = 0.03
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

    def disturb(self, ident: int) -> None: ...

    def cut_end(self, ident: int, stamp: float) -> np.ndarray | None: ...


@dataclass(frozen=True)
class CycleConfig:
    # The via points, m: above the belt after the grasp and above the target before it (lift), above the insertion
    # pose along the stem (approach: the cut end clears the medium) and back along it after the release (retract).
    # The spline through them rises about twice as high between them (app.planning.topp); within 70 % of these
    # heights of either end it keeps within 2 mm of the straight line along the via point's axis.
    lift: float = 0.025
    approach: float = 0.025
    retract: float = 0.025
    close_s: float = 0.10  # pneumatic actuation times
    open_s: float = 0.08
    push_s: float = 0.15
    method: CellPlanner = CellPlanner.TOPP
    max_sigma: float = 0.002  # m: a target whose predicted position is less certain is refused
    max_yaw_sigma: float = math.radians(3)  # the jaws tolerate a turn of 20°; the yaw must be far surer
    # m: the petiole → cut end length sets the depth one for one (25–30 mm allowed around 27.5): a target whose
    # length is less certain waits for more frames (the belt holds it), and rides off if they never make it so
    max_length_sigma: float = 0.0005
    yaw_replan: float = math.radians(5)  # a precomputed plan whose target's yaw has since moved this far is redone
    plan_compute_s: float = 0.05  # s a choice and its plan take on the target device, when made at the start
    # s a bend's search (topp.bend) may take on the target device: searched only where the belt's valve has nothing
    # due sooner, for the cycle's step that switches it waits on the search
    bend_s: float = 0.3
    intercept_iterations: int = 3
    retries: int = 1  # a cutting the jaws closed beside is gone for again this often, while it is a target
    # s the belt stands for a cutting in the pick zone that is no target yet (a miss being found again, a track
    # still uncertain) before it runs on and lets that cutting go
    hold_s: float = 2.0
    # Where the belt holds a target the arm cannot be at in time: this share of the pick zone's length from its
    # upstream end (in the middle the camera sees it best and the arm reaches it soonest).
    hold_at: float = 0.5

    @classmethod
    def from_config(cls, cfg: CellConfig) -> CycleConfig:
        """The [motion] table of the cell configuration (the planner, the via points' heights, the valves'
        actuation times, retries); the defaults where it has none."""
        if "motion" not in cfg.tables:
            return cls()
        r = cfg.section("motion")
        method = r.string("planner") if r.has("planner") else cls.method
        if method not in planner.CELL_PLANNERS:
            raise ConfigError(cfg.path, "motion.planner", f"one of {', '.join(planner.CELL_PLANNERS)}", method)
        method = CellPlanner(method)
        kw: dict = {"method": method}
        for key in ("lift", "approach", "retract", "close_s", "open_s", "push_s", "hold_s"):
            if r.has(key):
                kw[key] = r.number(key, positive=True)
        if r.has("retries"):
            kw["retries"] = r.integer("retries", minimum=0)
        if r.has("hold_at"):
            kw["hold_at"] = r.number("hold_at", nonneg=True)
            if kw["hold_at"] > 1:
                raise ConfigError(cfg.path, "motion.hold_at", "a share of the pick zone, 0 to 1", kw["hold_at"])
        return cls(**kw)


@dataclass
class CuttingRecord:
    track: int
    cell: int | None
    t_start: float
    t_grasp: float = math.nan
    t_insert: float = math.nan
    t_end: float = math.nan
    target_xyz: list[float] = field(default_factory=list)
    grasp_tool_xyz: list[float] = field(default_factory=list)
    insert_tool_xyz: list[float] = field(default_factory=list)
    stem_length: float = math.nan
    stem_length_sigma: float = math.nan  # its 1-σ as measured when chosen (m)
    outcome: str = ""
    plan_s: list[float] = field(default_factory=list)
    inclination: float = math.nan  # rad, as planned for the cell
    turn: float = math.nan  # rad, of the insertion about the vertical (layout.insertion_pose)
    rank_s: float = math.nan  # s computing the transfer's candidates, while the arm went for the cutting
    tracks_stamp: float = math.nan  # stamp of the newest frame in the tracks when the jaws closed
    retry: bool = False  # missed, and to be gone for again (its track disturbed, a target once more)
    fault: str = ""  # the fault that ended the cycle while this cutting was in hand
    # s: per leg (approach, transfer) the longer of the joints' rest-to-rest time and the TCP's straight line at
    # its speed limit, plus the valves' times; lower_bound_joint_s counts the joints alone
    lower_bound_s: float = math.nan
    lower_bound_joint_s: float = math.nan


class Cycle:
    def __init__(self, cfg: CellConfig, model: ArmModel, arm: Arm, tracks: Tracks, book: TrayBook,
                 cc: CycleConfig | None = None, sink: Sink | None = None,
                 geometry: CellGeometry | None = None, grading: GradingConfig | None = None) -> None:
        self.cfg, self.model, self.arm, self.tracker, self.book = cfg, model, arm, tracks, book
        self.cc = cc or CycleConfig()
        self.geometry = geometry or CellGeometry(cfg, model)
        self.motion = Motion(model, self.geometry, self.cc.method)
        self.grader = Grader(grading or GradingConfig.from_config(cfg))
        self.targets = Targets(cfg, self.cc, self.motion, tracks, self.grader)
        # The belt's commands, shared with the tracks; a cycle that only plans transfers has no tracks.
        self.belt: BeltTimeline = tracks.belt if tracks is not None else BeltTimeline(0.0, running=True)
        self._belt_on = False  # what the belt's valve was last told
        self._closed_at = math.nan  # when the gripper's valve closed the jaws on the current cutting
        self._stood_since: float | None = None  # the belt stands for a cutting that is no target yet
        # Tracks that left the pick zone untaken, and why the cell refused each (the report's `refused`), or why
        # grading rejected it (`rejected`); where each was last seen (x, y).
        self.left: dict[int, str] = {}
        self.rejected: dict[int, str] = {}
        self.left_xy: dict[int, tuple[float, float]] = {}
        self._left_axis: dict[int, tuple[float, float]] = {}  # (yaw, petiole → cut end length) as each left
        self._axis_seen: dict[int, tuple[float, float]] = {}
        self._same: set[int] = set()  # tracks on the stem of a cutting counted as it left
        self._announced: set[int] = set()  # verdicts recorded
        self._last_seen: dict[int, float] = {}
        self._gone: set[int] = set()  # tracks whose cutting the gripper took
        self._real: set[int] = set()  # tracks once confirmed: cuttings (an unconfirmed one may be a leaf's glint)
        self._scan_at = 0.0
        self.belt_stops = 0  # times the cell stopped the belt to hold a target (or to stop)
        self.transfers = Transfers(cfg, self.cc, self.motion)
        self.sink = sink or NullSink()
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
        self.model_period = 0.004  # the stepping period: a precomputed plan must start within half of it
        self._cur_lb_from: np.ndarray | None = None
        # The transfer's candidates, ranked while the arm goes for the cutting: for (cell, alpha, stem length).
        self._ranked: Ranked | None = None
        self.waiting = ""

    @property
    def state(self) -> str:
        return self._state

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
            self._belt_now(now, True)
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
        return self.transfers.plan(q, cell, stem_length, self._ranked)

    def _go(self, traj: JointTrajectory, now: float) -> None:
        if traj.duration > 0:  # already there: nothing to stream
            self.arm.play(traj)
        self._deadline = now + traj.duration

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
        self.belt.command(now, False)
        self._belt_on = False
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
        self._cur, self._next, self._ranked = None, None, None
        self.phase = Phase.NONE
        self._state, self.fault = FAULT, cause
        self.sink.state(now, FAULT, cause)
        log.error("fault: %s", cause)

    def _advance(self, now: float) -> None:
        self._belt_due(now)
        if now >= self._scan_at:
            self._scan_left(now)
        if self.arm.busy():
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
                self._belt_now(now, False)
                log.info("stopped")
                return
            self._start_cutting(now)
        elif self.phase == Phase.APPROACH:
            self.arm.set_valve("gripper", True)
            self.phase, self._deadline = Phase.CLOSING, now + self.cc.close_s
            self._closed_at = now
        elif self.phase == Phase.CLOSING and now >= self._deadline:
            self._grasped(now)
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

    # The belt.
    def _belt_now(self, now: float, running: bool) -> None:
        """Run (or stop) the belt from now on, whatever was scheduled."""
        self.belt.command(now, running)
        self._belt_due(now)

    def _belt_due(self, now: float) -> None:
        """The belt's valve as its timeline says now (a stop scheduled with a target falls due here)."""
        want = self.belt.commanded(now + 0.5 * self.model_period)
        if want != self._belt_on:
            self.arm.set_valve("belt", want)
            self._belt_on = want
            self.belt.command(now, want)  # when it switched, to the control period
            if want:
                self._stood_since = None
            else:
                self.belt_stops += 1

    def _belt_idle(self, now: float) -> None:
        """No target: a standing belt runs again, unless a cutting in the pick zone that is no target yet
        (found again after a miss, still uncertain) has had less than hold_s to become one."""
        if self.belt.commanded(now) or self.belt.scheduled(now):
            self._stood_since = None
            return
        bx = self.cfg.belt.pick_x
        waiting = any(bx[0] <= t.xy[0] <= bx[1] for t in self.tracker.tracks()
                      if t.ident not in self._taken and t.ident not in self.grader.verdict)
        self._stood_since = now if self._stood_since is None else self._stood_since
        if not waiting or now - self._stood_since >= self.cc.hold_s:
            log.info("belt runs: %s", "a cutting in the zone stayed no target" if waiting else "no target in the zone")
            self._belt_now(now, True)

    def _scan_left(self, now: float) -> None:
        """Tracks gone past the pick zone untaken (or lost beyond its end): counted with why they were refused."""
        self._scan_at = now + 0.1
        end = self.cfg.belt.pick_x[1]
        tracks = self.tracker.tracks()
        self._real.update(t.ident for t in tracks if t.confirmed)
        self._announce(tracks)
        seen = {t.ident: (float(t.xy[0]), float(t.xy[1])) for t in tracks}
        axes = {t.ident: (float(t.yaw), float(t.stem_length)) for t in tracks}
        for ident, (x, y) in list(self._last_seen.items()):
            if (ident in self._taken or ident in self._gone or ident in self.left or ident in self.rejected
                    or ident not in self._real or ident in self._same):
                continue
            if (ident in seen and seen[ident][0] > end + 0.01) or (ident not in seen and x > end - 0.03):
                at = seen.get(ident, (x, y))
                axis = axes.get(ident, self._axis_seen.get(ident, (math.nan, math.nan)))
                if any(_up_the_stem(at, axis, q, self._left_axis[o]) for o, q in self.left_xy.items()):
                    self._same.add(ident)  # another petiole of a cutting counted already (a leaf pair up its stem)
                    continue
                self.left_xy[ident] = at
                self._left_axis[ident] = axis
                for other in self._up_its_stem(ident):  # counted before it, yet of the same cutting: not another
                    self.rejected.pop(other, None)
                    self.left.pop(other, None)
                    self.left_xy.pop(other, None)
                    self._same.add(other)
                # A faint track is as often a leaf taken for a petiole as a cutting: it is no target, but it is not
                # counted as a cutting graded out.
                verdict = self.grader.final(ident)
                if verdict is not None and verdict != "faint":
                    self.rejected[ident] = verdict
                    log.info("cutting (track %d) rejected into the bin: %s", ident, verdict)
                    if ident not in self._announced:
                        self._announced.add(ident)
                        self.sink.cutting(self._now, {"track": ident, "outcome": "rejected", "reason": verdict})
                    continue
                why = verdict or self.targets.refused.get(ident, "not reached in time")
                self.left[ident] = why
                log.info("cutting (track %d) left the pick zone unstuck: %s", ident, why)
        self._last_seen = seen
        self._axis_seen = axes

    def _up_its_stem(self, ident: int) -> list[int]:
        """The tracks counted as they left that lie up the stem of track `ident`."""
        q, axis = self.left_xy[ident], self._left_axis[ident]
        return [o for o, p in self.left_xy.items() if o != ident and _up_the_stem(p, self._left_axis[o], q, axis)]

    def grade(self, tracks: list[TrackState]) -> None:
        """Each frame's tracks judged (a replay judges the same frames the same way)."""
        for t in tracks:
            if t.ident not in self._taken:
                self.grader.judge(t, tracks)

    def _announce(self, tracks: list[TrackState]) -> None:
        """Each new verdict into the recording (/cell/cutting, outcome rejected), with what it was judged on, so
        that a replay can judge the same frames by another rule."""
        for t in tracks:
            why = self.grader.verdict.get(t.ident)
            if why is None or t.ident in self._announced:
                continue
            self._announced.add(t.ident)
            self.sink.cutting(self._now, {"track": t.ident, "outcome": "rejected", "reason": why,
                                          "xy": t.xy.tolist(), "yaw": float(t.yaw), "stem_length": t.stem_length,
                                          "stem_length_sigma": t.stem_length_sigma, "confidence": t.confidence,
                                          "end_hits": t.end_hits, "straightness": t.straightness,
                                          "hits": t.hits})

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
                self._belt_idle(now)
            else:
                self._schedule_belt(self._next)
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
        # While the arm goes for it: the turns into its cell, ranked from where the jaws will close.
        t0 = time.perf_counter()
        alpha = self.transfers.alpha[cell]
        self._ranked = ((cell, alpha, nxt.stem_length),
                        self.transfers.rank(nxt.traj.sample(nxt.traj.duration)[0], cell, nxt.stem_length, alpha,
                                            bend=self.targets.quiet(self.belt, now)))
        self._cur.rank_s = time.perf_counter() - t0
        self.phase = Phase.APPROACH
        self.sink.target(now, {"track": t.ident, "cell": cell, "xyz": nxt.xyz.tolist(), "yaw": float(t.yaw),
                               "arrive_s": now + nxt.traj.duration, "stem_length": nxt.stem_length,
                               # what the choice was made from, for a replay to ask it again
                               "leave_s": nxt.t_leave, "q_from": nxt.q_from.tolist(), "tracks_stamp": t.stamp,
                               "chosen_s": nxt.t_chosen, "bend": nxt.bend})

    def _grasped(self, now: float) -> None:
        rec = self._cur
        rec.t_grasp = now
        # The newest frame in the tracks when the jaws closed: a replay retires or disturbs the track there too.
        rec.tracks_stamp = max((t.stamp for t in self.tracker.tracks()), default=math.nan)
        q = self.arm.joints()
        rec.grasp_tool_xyz = fk(self.model, q)[:3, 3].tolist()
        if self.arm.gripper_closed_empty():
            rec.outcome = "missed"
            self.arm.set_valve("gripper", False)
            self.book.release(rec.cell)
            # Still on the belt, perhaps pushed aside: gone for again once frames have found it, `retries` times.
            self._attempts[rec.track] = self._attempts.get(rec.track, 0) + 1
            if self._attempts[rec.track] <= self.cc.retries:
                self.tracker.disturb(rec.track)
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
        self._gone.update(self.tracker.retire(rec.track))
        # The arm is ready for the next: the belt brings it (a stop scheduled for this one is taken back).
        self._belt_now(now, True)
        c = self.cc
        found = self.transfer(q, rec.cell, rec.stem_length)
        self._ranked = None
        if found is None:
            self._fault(now, f"no collision-free transfer to tray cell {rec.cell}")
            return
        traj, ps, rec.inclination, rec.turn = found
        rec.plan_s.append(ps)
        q_i = traj.sample(traj.duration)[0]
        rec.lower_bound_s, rec.lower_bound_joint_s = self._lower_bound(self._cur_lb_from, q, q_i)
        self._go(traj, now)
        self.phase = Phase.TRANSFER
        # While the cutting travels: the next target, planned from the insertion pose onwards.
        # It leaves when the release is done: the push and the opening end on control periods, so a few periods
        # of slack make sure the plan waits for the arm, never the arm for a plan already stale.
        self._next = self.choose(now, q_i, now + traj.duration + c.push_s + c.open_s + 4 * self.model_period,
                                 bend=True)
        self._next_fresh = False
        if self._next is not None:
            self._schedule_belt(self._next)

    def _hanging(self, rec: CuttingRecord) -> float | None:
        """The stem below the jaws (m): from where the tool is, by the arm's own joints, to where the cut end lay
        when the valve closed them (the stem moves on with the belt no further once they meet it), along the stem.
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

    def _schedule_belt(self, choice: Choice) -> None:
        """The stop the choice was planned with, on the belt's timeline: the valve follows when it falls due."""
        if choice.belt_stop is not None:
            self.belt.command(choice.belt_stop, False)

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


def _up_the_stem(p: tuple[float, float], p_axis: tuple[float, float], q: tuple[float, float],
                 q_axis: tuple[float, float]) -> bool:
    """A petiole at p lies up the stem of the one at q (within SAME_STEM_LENGTH towards its tip, on its axis): of
    the same cutting, unless a cut end of its own was seen OTHER_END or more from q's (the next cutting of a
    row, lying on q's leaves: its cut end a gap, 8 cm or more, from q's). Axes: (yaw petiole → cut end, length
    to the cut end), NaN where unknown."""
    yaw, length = q_axis
    if not math.isfinite(yaw):
        return False
    d = np.array([math.cos(yaw), math.sin(yaw)])
    r = np.array(p) - np.array(q)
    if not (-SAME_STEM_LENGTH <= float(r @ d) <= 0.0 and abs(float(r[0] * d[1] - r[1] * d[0])) <= 0.006):
        return False
    p_yaw, p_length = p_axis
    if math.isfinite(p_yaw) and math.isfinite(p_length):
        if not math.isfinite(length):
            return False
        p_end = np.array(p) + p_length * np.array([math.cos(p_yaw), math.sin(p_yaw)])
        return float(np.linalg.norm(p_end - (np.array(q) + length * d))) <= OTHER_END
    return True
