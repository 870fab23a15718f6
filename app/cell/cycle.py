"""The sticking cycle: a state machine over tracks, tray book, planner and the arm.

States: idle → homing → running ⇄ paused, stopping → idle, and fault (from anywhere; `reset` clears it).
Commands: start, pause, resume, stop, reset, tray_replaced. The cell is stepped (`step(now)`) by whoever
owns time: a thread in the real cell, the simulator's scheduler in the twin, so both run the same code.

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
from dataclasses import asdict, dataclass, field, replace
from typing import Protocol

import numpy as np

from app import layout
from app.cell.traybook import TrayBook, TrayFull
from app.config import CellConfig, ConfigError
from app.kinematics import ik
from app.kinematics.fk import fk
from app.kinematics.model import ArmModel
from app.names import Named
from app.perception.tracker import TrackState
from app.planning import planner, topp
from app.planning.collision import CellGeometry, Collision
from app.planning.errors import PlanningError, Refused
from app.planning.planner import CellPlanner
from app.planning.trajectory import JointTrajectory
from app.record.sink import NullSink, Sink

log = logging.getLogger("cell")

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
# Via points at these multiples of the configured heights, in turn, where the lower ones' path would touch
# the cell: a higher detour with the time-optimal planner is shorter than the other planner's path.
CLEARANCES = (1.0, 2.0, 3.0)
# Turns of the insertion about the vertical (layout.insertion_pose): upright, the cutting does not mind how
# it is turned about its stem (leaning, its lean turns too), and the right turn spares the wrist: on average
# the transfer is about 0.12 s shorter and the approach after it 0.05 s. Beyond ±90° the wrist would lead.
TURNS = np.radians(np.arange(-90.0, 91.0, 10.0))
RANKED = 3  # clear candidates kept; the first is nearly always planned clear from where the jaws closed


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

    def fault(self) -> str | None:
        """The latched fault's cause, or None."""


class Tracks(Protocol):
    def tracks(self) -> list[TrackState]: ...

    def predict(self, ident: int, stamp: float) -> TrackState: ...

    def retire(self, ident: int) -> None: ...

    def disturb(self, ident: int) -> None: ...


@dataclass(frozen=True)
class CycleConfig:
    lift: float = 0.035  # m above the belt after the grasp, and above the target before it
    approach: float = 0.035  # m above the insertion pose (along the stem): the cut end clears the medium
    retract: float = 0.035
    close_s: float = 0.10  # pneumatic actuation times
    open_s: float = 0.08
    push_s: float = 0.15
    method: CellPlanner = CellPlanner.TOPP
    max_sigma: float = 0.002  # m: a target whose predicted position is less certain is refused
    max_yaw_sigma: float = math.radians(3)  # the jaws tolerate a turn of 20°; the yaw must be far surer
    yaw_replan: float = math.radians(5)  # a precomputed plan whose target's yaw has since moved this far is redone
    plan_compute_s: float = 0.05  # s a choice and its plan take on the target device, when made at the start
    intercept_iterations: int = 3
    retries: int = 1  # a cutting the jaws closed beside is gone for again this often, while it is a target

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
        for key in ("lift", "approach", "retract", "close_s", "open_s", "push_s"):
            if r.has(key):
                kw[key] = r.number(key, positive=True)
        if r.has("retries"):
            kw["retries"] = r.integer("retries", minimum=0)
        return cls(**kw)


@dataclass(frozen=True)
class Choice:
    """A target and the approach to it: leaving q_from at t_leave, the jaws close on the cutting at xyz."""

    track: TrackState
    traj: JointTrajectory
    plan_s: float
    stem_length: float
    xyz: np.ndarray
    q_from: np.ndarray
    t_leave: float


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
    outcome: str = ""
    plan_s: list[float] = field(default_factory=list)
    inclination: float = math.nan  # rad, as planned for the cell
    turn: float = math.nan  # rad, of the insertion about the vertical (layout.insertion_pose)
    rank_s: float = math.nan  # s computing the transfer's candidates, while the arm went for the cutting
    tracks_stamp: float = math.nan  # stamp of the newest frame in the tracks when the jaws closed
    retry: bool = False  # missed, and to be gone for again (its track disturbed, a target once more)
    lower_bound_s: float = math.nan


class Cycle:
    def __init__(self, cfg: CellConfig, model: ArmModel, arm: Arm, tracks: Tracks, book: TrayBook,
                 cc: CycleConfig | None = None, sink: Sink | None = None,
                 geometry: CellGeometry | None = None) -> None:
        self.cfg, self.model, self.arm, self.tracker, self.book = cfg, model, arm, tracks, book
        self.cc = cc or CycleConfig()
        self.geometry = geometry or CellGeometry(cfg, model)
        self.sink = sink or NullSink()
        self._now = 0.0
        self._state = IDLE
        self.phase = Phase.NONE
        self.records: list[CuttingRecord] = []
        self._cells = layout.tray_cells(cfg)
        self._alpha = self._inclinations()
        self._deadline = 0.0
        self._next: Choice | None = None
        self._cur: CuttingRecord | None = None
        self._cur_cell: int | None = None
        self._taken: set[int] = set()
        self._attempts: dict[int, int] = {}
        self._retry_at = 0.0
        self._fresh_lead = self.cc.plan_compute_s
        self._next_fresh = False
        self.model_period = 0.004  # the stepping period: a precomputed plan must start within half of it
        self._cur_lb_from: np.ndarray | None = None
        # The transfer's candidates, ranked while the arm goes for the cutting: for (cell, alpha, stem length).
        self._ranked: tuple[tuple[int, float, float], list[tuple[float, float]]] | None = None
        self.waiting = ""

    @property
    def state(self) -> str:
        return self._state

    @state.setter
    def state(self, new: str) -> None:
        if new != self._state:
            self._state = new
            self.sink.state(self._now, new)

    # Operator commands.
    def start(self, now: float) -> None:
        if self.state == IDLE:
            try:
                home = self._plan_to(self.arm.joints(), self.model.home)
            except PlanningError as e:
                self._state = FAULT
                self.sink.state(now, FAULT, f"no clear way home: {e}")
                log.error("fault: no clear way home: %s", e)
                return
            self.state, self.phase = HOMING, Phase.HOMING
            self._go(home, now)
            self.arm.set_valve("belt", True)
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
            self.state, self.phase, self._next = IDLE, Phase.NONE, None
            log.info("reset")

    def tray_replaced(self) -> None:
        self.book.replace_tray()
        log.info("tray replaced: tray %d", self.book.tray_id)

    def _alphas_from(self, alpha: float) -> list[float]:
        """alpha, then 5° less at a time, down to 5° inside the accepted range."""
        lo = self.cfg.insertion.inclination_range[0] + math.radians(5)
        out = [alpha]
        while out[-1] - math.radians(5) >= lo - 1e-9:
            out.append(out[-1] - math.radians(5))
        return out

    def _inclinations(self) -> list[float]:
        """Per tray cell, the steepest inclination (the configured one first, then 5° less at a time, not
        below 5° inside the accepted range) whose insertion and pre-insertion poses are reachable and clear
        of the tray unturned: over the far cells the forearm would reach down into the tray at 90°. Some
        turns would let it in upright there, but only by a wrist's detour that costs more time than the
        lean."""
        out = []
        for i, cell in enumerate(self._cells):
            for alpha in self._alphas_from(self.cfg.insertion.inclination):
                poses = [layout.insertion_pose(self.cfg, cell, alpha, lift) for lift in (self.cc.approach, 0.0)]
                if self._clear(poses, self.model.home):
                    out.append(alpha)
                    break
            else:
                raise ValueError(f"tray cell {i}: no inclination in the accepted range reaches it clear of the tray")
        return out

    # Planning.
    def _plan(self, waypoints: np.ndarray, fallback: bool = True) -> tuple[JointTrajectory, float]:
        """A trajectory through the waypoints that is clear of the cell (Collision where none is found); with
        `fallback`, the other planners where the configured one's path would touch."""
        methods = [self.cc.method] + [m for m in planner.CELL_PLANNERS if m != self.cc.method and fallback]
        return planner.plan_clear(self.model, waypoints, methods, self.geometry.check)

    def _plan_to(self, a: np.ndarray, b: np.ndarray) -> JointTrajectory:
        w = np.array([a, a + (b - a) / 3, a + 2 * (b - a) / 3, b])
        return self._plan(w)[0]

    def _q(self, pose: np.ndarray, near: np.ndarray) -> np.ndarray:
        return ik.ik(self.model, pose, current=near)

    def _clear(self, poses: list[np.ndarray], near: np.ndarray) -> bool:
        """Each pose reachable (IK from the one before, the first from `near`) and clear of the cell."""
        q = near
        try:
            for pose in poses:
                q = self._q(pose, q)
                if self.geometry.contact(q) is not None:
                    return False
        except (ik.Unreachable, ik.OutOfLimits):
            return False
        return True

    def choose(self, now: float, q_from: np.ndarray, t_leave: float) -> Choice | None:
        """The next target and its approach trajectory, leaving q_from at t_leave: the first confirmed,
        certain, reachable track whose intercept lies in the pick zone. A function of the tracks, q_from
        and t_leave only, so a replay asks it again with the recorded ones."""
        bx = self.cfg.belt.pick_x
        cands = [t for t in self.tracker.tracks()
                 if t.confirmed and t.ident not in self._taken and math.isfinite(t.yaw)
                 and t.yaw_sigma <= self.cc.max_yaw_sigma]
        # Most downstream first: it leaves the zone first.
        cands.sort(key=lambda t: -float(t.xy @ np.array([1.0, 0.0])))
        for t in cands:
            # Cheap checks before any planning: in the zone and certain enough a typical approach later.
            guess = self.tracker.predict(t.ident, t_leave + 1.2)
            if guess.position_sigma > self.cc.max_sigma or not (bx[0] <= guess.xy[0] <= bx[1]):
                log.debug("track %d not yet: %.1f mm, x %.3f", t.ident, 1000 * guess.position_sigma, guess.xy[0])
                continue
            try:
                return self._intercept(t, q_from, t_leave, now)
            except PlanningError as e:  # out of the zone, uncertain, out of reach or limits, no clear way
                log.debug("track %d refused: %s", t.ident, e)
        return None

    def _intercept(self, t: TrackState, q_from: np.ndarray, t_leave: float, now: float) -> Choice:
        """The approach that meets track t where it will be when the gripper arrives (Refused where that
        lies outside the pick zone or is not certain enough)."""
        bx, by = self.cfg.belt.pick_x, self.cfg.belt.pick_y
        c = self.cc
        arrive = t_leave + 1.5
        total_plan = 0.0
        for _ in range(c.intercept_iterations):
            pred = self.tracker.predict(t.ident, arrive)
            if pred.position_sigma > c.max_sigma:
                raise Refused(f"uncertain: {1000 * pred.position_sigma:.1f} mm at +{arrive - now:.2f} s")
            if not (bx[0] <= pred.xy[0] <= bx[1] and by[0] <= pred.xy[1] <= by[1]):
                raise Refused("outside the pick zone")
            xyz = np.array([pred.xy[0], pred.xy[1], pred.z])
            grasp = layout.grasp_pose(pred.yaw, xyz)
            traj, ps = self._approach(q_from, grasp)
            total_plan += ps
            arrive = t_leave + traj.duration
        length = t.stem_length if math.isfinite(t.stem_length) else self.cfg.insertion.grip_to_stem_end
        return Choice(t, traj, total_plan, length, xyz, q_from, t_leave)

    def _approach(self, q_from: np.ndarray, grasp: np.ndarray) -> tuple[JointTrajectory, float]:
        """From the insertion pose up along the stem (from an empty grasp straight up), over the target and down
        to the grasp pose; through higher via points where the direct ones would touch the belt (the wrist
        turns over on the way)."""
        c, err = self.cc, None
        pose_from = fk(self.model, q_from)
        # Up along the stem of the cutting just stuck; straight up from the belt where the jaws closed on nothing.
        up = pose_from[:3, 1] if pose_from[2, 1] > 0.5 else np.array([0.0, 0.0, 1.0])
        for clear in CLEARANCES:
            retract = pose_from.copy()
            retract[:3, 3] = pose_from[:3, 3] + up * c.retract * clear
            above = grasp.copy()
            above[2, 3] += c.lift * clear
            try:
                q_r = self._q(retract, q_from)
                q_above = self._q(above, q_r)
                q_g = self._q(grasp, q_above)
                return self._plan(np.array([q_from, q_r, q_above, q_g]), fallback=clear == CLEARANCES[-1])
            except Collision as e:
                err = e
        raise err

    def _still_valid(self, planned, now: float) -> bool:
        try:
            cur = self.tracker.predict(planned.ident, now)
        except KeyError:
            return False
        return abs(math.remainder(cur.yaw - planned.yaw, math.tau)) <= self.cc.yaw_replan

    def _go(self, traj: JointTrajectory, now: float) -> None:
        if traj.duration > 0:  # already there: nothing to stream
            self.arm.play(traj)
        self._deadline = now + traj.duration

    # The state machine.
    def step(self, now: float) -> None:
        self._now = now
        cause = self.arm.fault()
        if cause and self.state != FAULT:
            self._state = FAULT
            self.sink.state(now, FAULT, cause)
            log.error("fault: %s", cause)
            if self._cur_cell is not None and self.phase in (Phase.APPROACH, Phase.CLOSING, Phase.TRANSFER):
                # Nothing went into the tray yet: the cut end enters the medium only with the push.
                self.book.release(self._cur_cell)
            return
        if self.state in (IDLE, FAULT) or self.arm.busy():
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
                self.arm.set_valve("belt", False)
                log.info("stopped")
                return
            self._start_cutting(now)
        elif self.phase == Phase.APPROACH:
            self.arm.set_valve("gripper", True)
            self.phase, self._deadline = Phase.CLOSING, now + self.cc.close_s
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
            elif not self._still_valid(nxt.track, now):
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
                                  stem_length=nxt.stem_length, plan_s=[nxt.plan_s])
        self._cur_cell = cell
        self._cur_lb_from = q_from
        self._go(nxt.traj, now)
        # While the arm goes for it: the turns into its cell, ranked from where the jaws will close.
        t0 = time.perf_counter()
        alpha = self._alpha[cell]
        self._ranked = ((cell, alpha, nxt.stem_length),
                        self._rank(nxt.traj.sample(nxt.traj.duration)[0], cell, nxt.stem_length, alpha))
        self._cur.rank_s = time.perf_counter() - t0
        self.phase = Phase.APPROACH
        self.sink.target(now, {"track": t.ident, "cell": cell, "xyz": nxt.xyz.tolist(), "yaw": float(t.yaw),
                               "arrive_s": now + nxt.traj.duration, "stem_length": nxt.stem_length,
                               # what the choice was made from, for a replay to ask it again
                               "leave_s": nxt.t_leave, "q_from": nxt.q_from.tolist(), "tracks_stamp": t.stamp})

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
        # The cutting is off the belt: one laid where it lay (a belt standing still) is another cutting.
        self.tracker.retire(rec.track)
        c = self.cc
        found = self.transfer(q, rec.cell, rec.stem_length)
        self._ranked = None
        if found is None:
            self._state = FAULT
            self.sink.state(now, FAULT, f"no collision-free transfer to tray cell {rec.cell}")
            log.error("fault: no collision-free transfer to tray cell %d", rec.cell)
            return
        traj, ps, rec.inclination, rec.turn = found
        rec.plan_s.append(ps)
        q_i = traj.sample(traj.duration)[0]
        rec.lower_bound_s = (planner.rest_to_rest_time(self._cur_lb_from, q, self.model.max_velocity,
                                               self.model.max_acceleration)
                             + planner.rest_to_rest_time(q, q_i, self.model.max_velocity, self.model.max_acceleration)
                             + c.close_s + c.push_s + c.open_s)
        self._go(traj, now)
        self.phase = Phase.TRANSFER
        # While the cutting travels: the next target, planned from the insertion pose onwards.
        # It leaves when the release is done: the push and the opening end on control periods, so a few periods
        # of slack make sure the plan waits for the arm, never the arm for a plan already stale.
        self._next = self.choose(now, q_i, now + traj.duration + c.push_s + c.open_s + 4 * self.model_period)
        self._next_fresh = False

    def _transfer_waypoints(self, q: np.ndarray, cell: int, stem_length: float, alpha: float, turn: float,
                            clear: float) -> np.ndarray:
        """Grasp → lift → above the cell → inserted, the via points `clear` times the configured heights."""
        c, cell_xyz = self.cc, self._cells[cell]
        lift_pose = fk(self.model, q)
        lift_pose[:3, 3] += np.array([0.0, 0.0, c.lift * clear])
        above = _insertion_pose(self.cfg, cell_xyz, stem_length, alpha, c.approach * clear, turn)
        ins = _insertion_pose(self.cfg, cell_xyz, stem_length, alpha, 0.0, turn)
        q_l = self._q(lift_pose, q)
        q_a = self._q(above, q_l)
        return np.array([q, q_l, q_a, self._q(ins, q_a)])

    def _rank(self, q: np.ndarray, cell: int, stem_length: float, alpha: float) -> list[tuple[float, float]]:
        """The first few (turn, clearance) pairs for the transfer from q into the cell at inclination alpha,
        fastest first, whose path (timed roughly) stays clear of the cell."""
        cell_xyz, timed = self._cells[cell], []
        for turn in TURNS:
            if not self._clear([_insertion_pose(self.cfg, cell_xyz, stem_length, alpha, 0.0, float(turn))], q):
                continue  # the insertion pose itself touches or is out of reach: no via point helps
            for clear in CLEARANCES:
                try:
                    rough = topp.rough(self.model, self._transfer_waypoints(q, cell, stem_length, alpha,
                                                                            float(turn), clear))
                except PlanningError:  # out of reach or limits, or a path that stalls
                    continue
                timed.append((rough.duration, float(turn), clear, rough))
        out = []
        for _, turn, clear, rough in sorted(timed, key=lambda r: r[0]):
            try:
                self.geometry.check(rough)
            except Collision:
                continue
            out.append((turn, clear))
            if len(out) == RANKED:
                break
        return out

    def transfer(self, q: np.ndarray, cell: int, stem_length: float
                 ) -> tuple[JointTrajectory, float, float, float] | None:
        """The fastest clear transfer found from q into tray cell `cell`: (trajectory, compute s, inclination,
        turn), or None. The cell's inclination first, less steep where that touches; at each, the turns as
        ranked (for the first, while the arm went for the cutting, from where the jaws were to close); where
        none of them is clear, the unturned one through ever higher via points with every planner."""
        for alpha in self._alphas_from(self._alpha[cell]):
            key = (cell, alpha, stem_length)
            ranked = self._ranked[1] if self._ranked and self._ranked[0] == key else \
                self._rank(q, cell, stem_length, alpha)
            tries = [(t, c, False) for t, c in ranked]
            if self._clear([_insertion_pose(self.cfg, self._cells[cell], stem_length, alpha, 0.0)], q):
                last = CLEARANCES[-1]
                tries += [(0.0, c, c == last) for c in CLEARANCES if (0.0, c) not in ranked or c == last]
            for turn, clear, fallback in tries:
                try:
                    w = self._transfer_waypoints(q, cell, stem_length, alpha, turn, clear)
                    traj, ps = self._plan(w, fallback=fallback)
                    return traj, ps, alpha, turn
                except PlanningError as e:  # a Collision, IK out of reach or limits, or no planner reaching it
                    log.info("transfer to cell %d at %.0f°, turned %.0f°: %s", cell, math.degrees(alpha),
                             math.degrees(turn), e)
        return None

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
        self.records.append(rec)
        self.sink.cutting(now, asdict(rec))
        if rec.outcome == "planted":
            self.book.finish(rec.cell, True, asdict(rec))
        self._cur, self._cur_cell = None, None


def _insertion_pose(cfg: CellConfig, cell_xyz: np.ndarray, stem_length: float, alpha: float,
                    lift: float, turn: float = 0.0) -> np.ndarray:
    """The config's insertion pose at inclination alpha with this cutting's own petiole → cut-end length."""
    c = replace(cfg, insertion=replace(cfg.insertion, grip_to_stem_end=stem_length))
    return layout.insertion_pose(c, cell_xyz, alpha, lift=lift, turn=turn)

