"""The cycle's choice of its next target: the most downstream confirmed, certain track it can meet in the pick
zone, and the approach that meets it there. A function of the tracks, the joints it leaves from and when, so
a replay asks it again with the recorded ones."""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np

from app import layout
from app.cell.grading import Grader, GradingConfig
from app.cell.motion import Motion
from app.cell.values import CycleConfig, GripperConfig
from app.config import CellConfig, ConfigError
from app.errors import NoPath, OutOfLimits, PlanningError, Refused, Unreachable
from app.kinematics.fk import fk
from app.perception.belt import BeltTimeline
from app.perception.tracker import TrackState
from app.planning.collision import Collision
from app.planning.trajectory import JointTrajectory

log = logging.getLogger("cell")

# Via points at these multiples of the configured heights, in turn, where the lower ones' path would touch
# the cell: a higher detour with the time-optimal planner is shorter than the other planner's path.
CLEARANCES = (1.0, 2.0, 3.0)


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
    # When the belt stops so that the target waits in reach (scheduled on the belt with the choice); None where
    # the belt is not run any more.
    belt_stop: float | None = None
    t_chosen: float = math.nan  # when the choice was made (what the belt had been told by then counts)
    bend: bool = False  # chosen with a bend of its path asked for (choose's `bend`, what a replay asks again)


# What the report counts a refused cutting under, per kind of planning failure: one name per kind, not a
# message per cutting (the log keeps the message).
_REASONS = ((Collision, "no clear way"), (OutOfLimits, "out of the joints' limits"), (Unreachable, "out of reach"),
            (NoPath, "no timed path"))


def _reason(e: PlanningError) -> str:
    for kind, name in _REASONS:
        if isinstance(e, kind):
            return name
    return str(e).split(":")[0]  # Refused: "outside the pick zone", "uncertain"


class Targets:
    """cc: the cycle's configuration (max_sigma, max_yaw_sigma, yaw_replan, intercept_iterations, lift, retract)."""

    def __init__(self, cfg: CellConfig, cc: CycleConfig, motion: Motion, tracks, grader: Grader | None = None) -> None:
        self.cfg, self.cc, self.motion, self.tracks = cfg, cc, motion, tracks
        # A target is taken only where the jaws will close on it: its position and yaw surer than they tolerate.
        jaws = GripperConfig.from_config(cfg)
        if cc.max_sigma >= jaws.margin:
            raise ConfigError(cfg.path, "gripper.margin", f"wider than a target's position is known (max_sigma "
                              f"{cc.max_sigma} m)", jaws.margin)
        if 3 * cc.max_yaw_sigma >= jaws.yaw_tolerance:
            raise ConfigError(cfg.path, "gripper.yaw_tolerance_deg", "more than three times a target's yaw "
                              f"uncertainty ({math.degrees(cc.max_yaw_sigma):.1f}°)", math.degrees(jaws.yaw_tolerance))
        self.model = motion.model
        self.refused: dict[int, str] = {}  # per track, why it was last not chosen
        self.grader = grader or Grader(GradingConfig(enabled=False))

    def hold(self, t: TrackState, now: float):
        """The belt as it will run if track t is the target: its timeline, with a stop at the latest time that
        leaves t waiting at the hold point (cc.hold_at of the pick zone's length downstream; further on the camera
        sees it less well), and that stop's time (None where the belt stops anyway)."""
        belt = self.tracks.belt.copy()
        cur = self.tracks.predict(t.ident, now)
        v = float(cur.velocity[0])
        if v <= 0 or not belt.commanded(math.inf):  # riding no belt, or the belt stops anyway
            return belt, None
        bx = self.cfg.belt.pick_x
        left = (bx[0] + self.cc.hold_at * (bx[1] - bx[0]) - float(cur.xy[0])) / v  # s at full speed
        t_stop = belt.stop_for(now, max(0.0, left))
        if not math.isfinite(t_stop):
            return belt, None
        belt.command(t_stop, False)
        return belt, t_stop

    def quiet(self, belt: BeltTimeline, now: float) -> bool:
        """No belt switch falls due within cc.bend_s: a bend may be searched (the cycle's step that switches the
        belt's valve waits on the search)."""
        return all(t > now + self.cc.bend_s for t, _ in belt.scheduled(now))

    def choose(self, now: float, q_from: np.ndarray, t_leave: float, taken: set[int], bend: bool = False
               ) -> Choice | None:
        """The next target and its approach trajectory, leaving q_from at t_leave: the first confirmed,
        certain, reachable track within spec (the grader's) whose intercept lies in the pick zone. A function of
        the tracks, q_from and t_leave only, so a replay asks it again with the recorded ones. `bend`: the
        approach's path bent as gets there soonest (topp.bend: a search of about a tenth of a second, for a
        choice made while the arm is busy)."""
        bx = self.cfg.belt.pick_x
        cands = []
        tracks = self.tracks.tracks()
        for t in tracks:
            if t.ident in taken:
                continue
            if self.grader.judge(t, tracks) is not None:
                continue  # out of spec: it rides off into the reject bin
            if not t.confirmed:
                self.refused[t.ident] = "not confirmed"
            elif not math.isfinite(t.yaw):
                self.refused[t.ident] = "no stem end seen"
            elif t.yaw_sigma > self.cc.max_yaw_sigma:
                self.refused[t.ident] = "yaw uncertain"
            elif t.stem_length_sigma > self.cc.max_length_sigma:
                self.refused[t.ident] = "length uncertain"
            else:
                cands.append(t)
        # Most downstream first: it leaves the zone first.
        cands.sort(key=lambda t: -float(t.xy @ np.array([1.0, 0.0])))
        for t in cands:
            # Cheap checks before any planning: in the zone and certain enough a typical approach later.
            held = self.hold(t, now)
            guess = self.tracks.predict(t.ident, t_leave + 1.2, held[0])
            if guess.position_sigma > self.cc.max_sigma:
                self.refused[t.ident] = "position uncertain"
                continue
            if not (bx[0] <= guess.xy[0] <= bx[1]):
                log.debug("track %d not yet: x %.3f", t.ident, guess.xy[0])
                continue
            try:
                return self.intercept(t, q_from, t_leave, now, held, bend)
            except PlanningError as e:  # out of the zone, uncertain, out of reach or limits, no clear way
                bend = False  # one search a choice: the step that switches the belt's valve waits on it
                self.refused[t.ident] = _reason(e)
                log.debug("track %d refused: %s", t.ident, e)
        return None

    def intercept(self, t: TrackState, q_from: np.ndarray, t_leave: float, now: float, held=None,
                  bend: bool = False) -> Choice:
        """The approach that meets track t where it will be when the gripper arrives (Refused where that
        lies outside the pick zone or is not certain enough); `bend`: its path bent as gets there soonest, the
        bend searched for the first intercept and kept for the next (they move the target by millimetres)."""
        bx, by = self.cfg.belt.pick_x, self.cfg.belt.pick_y
        c = self.cc
        belt, t_stop = held or self.hold(t, now)  # held: hold(t, now), already worked out
        arrive = t_leave + 1.5
        asked, bend = bend, bend and self.quiet(belt, now)  # the belt as it runs with this target held
        total_plan, shape, searched = 0.0, None, not bend
        for _ in range(c.intercept_iterations):
            pred = self.tracks.predict(t.ident, arrive, belt)
            if pred.position_sigma > c.max_sigma:
                raise Refused(f"uncertain: {1000 * pred.position_sigma:.1f} mm at +{arrive - now:.2f} s")
            if not (bx[0] <= pred.xy[0] <= bx[1] and by[0] <= pred.xy[1] <= by[1]):
                raise Refused("outside the pick zone")
            xyz = np.array([pred.xy[0], pred.xy[1], pred.z])
            grasp = layout.grasp_pose(pred.yaw, xyz)
            traj, ps, shape = self.approach(q_from, grasp, shape, search=not searched)
            searched = True
            total_plan += ps
            arrive = t_leave + traj.duration
        length = t.stem_length if math.isfinite(t.stem_length) else self.cfg.insertion.grip_to_stem_end
        return Choice(t, traj, total_plan, length, xyz, q_from, t_leave,
                      t_stop if t_stop is not None and t_stop < arrive else None, now, asked)

    def approach(self, q_from: np.ndarray, grasp: np.ndarray, bend: tuple[float, np.ndarray | None] | None = None,
                 search: bool = False) -> tuple[JointTrajectory, float, tuple[float, np.ndarray | None]]:
        """From the insertion pose up along the stem (from an empty grasp straight up), over the target and down
        to the grasp pose; through higher via points where the direct ones would touch the belt (the wrist
        turns over on the way). (trajectory, compute s, (clearance, bend) of its path): `bend` (clearance, bend)
        from an approach to nearly the same place is used at that clearance only; with `search` the first via
        points planned get the bend that gets through them soonest (one search)."""
        c, err, spent = self.cc, None, 0.0
        pose_from = fk(self.model, q_from)
        # Up along the stem of the cutting just stuck; straight up from the belt where the jaws closed on nothing.
        up = pose_from[:3, 1] if pose_from[2, 1] > 0.5 else np.array([0.0, 0.0, 1.0])
        for clear in CLEARANCES:
            retract = pose_from.copy()
            retract[:3, 3] = pose_from[:3, 3] + up * c.retract * clear
            above = grasp.copy()
            above[2, 3] += c.lift * clear
            try:
                q_r = self.motion.q(retract, q_from)
                q_above = self.motion.q(above, q_r)
                w = np.array([q_from, q_r, q_above, self.motion.q(grasp, q_above)])
                b = bend[1] if bend is not None and bend[0] == clear else None
                if search:
                    t0 = time.perf_counter()
                    b, search = self.motion.bend(w), False
                    spent += time.perf_counter() - t0
                traj, ps = self.motion.plan(w, fallback=clear == CLEARANCES[-1], bend=b)
                return traj, ps + spent, (clear, b)
            except Collision as e:
                err = e
        raise err

    def still_valid(self, planned, now: float) -> bool:
        try:
            cur = self.tracks.predict(planned.ident, now)
        except KeyError:
            return False
        return abs(math.remainder(cur.yaw - planned.yaw, math.tau)) <= self.cc.yaw_replan
