"""The cycle's choice of its next target: the most downstream confirmed, certain track it can meet in the pick
zone, and the approach that meets it there. A function of the tracks, the joints it leaves from and when, so
a replay asks it again with the recorded ones."""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, replace

import numpy as np

from app import layout
from app.cell.grading import Grader, GradingConfig
from app.cell.motion import Motion
from app.cell.values import CycleConfig, Grasp, GripperConfig
from app.config import CellConfig, ConfigError
from app.errors import NoPath, OutOfLimits, PlanningError, Refused, Unreachable
from app.kinematics.fk import fk
from app.perception.belt import BeltTimeline
from app.perception.tracker import TrackState
from app.planning import follow
from app.planning.collision import Collision
from app.planning.trajectory import JointTrajectory, PolySegment

log = logging.getLogger("cell")

# Via points at these multiples of the configured heights, in turn, where the lower ones' path would touch
# the cell: a higher detour with the time-optimal planner is shorter than the other planner's path.
CLEARANCES = (1.0, 2.0, 3.0)
RIDE_SHARES = (0.9, 0.8, 0.7)
# s the belt stands before the jaws arrive (grasp = "stop"): the arrival the stop was planned for may differ by
# some milliseconds from the last plan's
STAND_MARGIN_S = 0.05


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
    # s of the trajectory at which the jaws meet the cutting (its end, on a standing belt); the valve is told close_s
    # and a control period before, so that its output reaches the I/O node as the jaws start to close
    meet: float = math.nan
    # grasp = "track": the trajectory's window on the belt (the cell's times, from its start until the jaws hold
    # the stem), which no later belt command may change; and the belt's timeline it was planned on
    ride: tuple[float, float] | None = None
    belt: BeltTimeline | None = None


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

    def __init__(self, cfg: CellConfig, cc: CycleConfig, motion: Motion, tracks, grader: Grader | None = None,
                 period: float = 0.004) -> None:
        self.cfg, self.cc, self.motion, self.tracks = cfg, cc, motion, tracks
        # A trajectory played at a step is taken at the loop's next cycle and latched by the drives at the SYNC
        # after: its t = 0 is this long after t_leave at the tool.
        self.period, self.lag = period, 2 * period
        # A target is taken only where the jaws will close on it: its position and yaw surer than they tolerate.
        jaws = GripperConfig.from_config(cfg)
        if cc.max_sigma >= jaws.margin:
            raise ConfigError(cfg.path, "gripper.margin", f"wider than a target's position is known (max_sigma "
                              f"{cc.max_sigma} m)", jaws.margin)
        if 3 * cc.max_yaw_sigma >= jaws.yaw_tolerance:
            raise ConfigError(cfg.path, "gripper.yaw_tolerance_deg", "more than three times a target's yaw "
                              f"uncertainty ({math.degrees(cc.max_yaw_sigma):.1f}°)", math.degrees(jaws.yaw_tolerance))
        self.model = motion.model
        # An approach that rides the belt at its end is planned within a share of the joints' limits and the TCP's
        # less the belt's speed: the ride's own motion comes on top. The ridden trajectory is checked against the
        # limits themselves, and planned again within the next share where it goes past them. (Within the limits
        # themselves it went past them nearly always: the time-optimal approach brakes at them as the ride begins.)
        m = self.model
        self.ride_motions = [Motion(replace(m, max_velocity=k * m.max_velocity, max_acceleration=k * m.max_acceleration,
                                            max_tcp_speed=max(0.05, m.max_tcp_speed - cfg.belt.speed)),
                                    motion.geometry, motion.method) for k in RIDE_SHARES]
        self.refused: dict[int, str] = {}  # per track, why it was last not chosen
        self.grader = grader or Grader(GradingConfig(enabled=False))

    def hold(self, t: TrackState, now: float, stand_by: float = math.inf):
        """The belt as it will run if track t is the target: its timeline, with a stop at the latest time that
        leaves t waiting at the hold point (cc.hold_at of the pick zone's length downstream; further on the camera
        sees it less well), or that has the belt standing by `stand_by`, whichever comes first; and that stop's
        time (None where the belt stops anyway)."""
        belt = self.tracks.belt.copy()
        # From the loop's next cycle: what the valve was told this step (the belt run again) takes effect then.
        start = now + self.period
        cur = self.tracks.predict(t.ident, start)
        v = float(cur.velocity[0])
        if v <= 0:  # riding no belt
            return belt, None
        stand = max(now, stand_by - belt.ramp_s - STAND_MARGIN_S)  # the latest stop that has it standing by then
        if not belt.commanded(math.inf):  # the belt stops anyway: in time, or earlier for the jaws (grasp = "stop")
            stops = [tc for tc, run in belt.scheduled(now) if not run]
            if not stops or stops[-1] <= stand:
                return belt, None
            t_stop = max(now + self.period, stand)
            belt.command(t_stop, False)
            return belt, t_stop
        bx = self.cfg.belt.pick_x
        left = (bx[0] + self.cc.hold_at * (bx[1] - bx[0]) - float(cur.xy[0])) / v  # s at full speed
        t_stop = min(belt.stop_for(start, max(0.0, left)), stand)
        if not math.isfinite(t_stop):
            return belt, None
        t_stop = max(now + self.period, t_stop)  # the valve's output reaches the belt at the loop's next cycle
        belt.command(t_stop, False)
        return belt, t_stop

    def quiet(self, belt: BeltTimeline, now: float) -> bool:
        """No belt switch falls due within cc.bend_s: a bend may be searched (the cycle's step that switches the
        belt's valve waits on the search)."""
        # What the valve has already been told (it reaches the belt at the loop's next cycle) is no switch to come.
        return all(t > now + self.cc.bend_s for t, _ in belt.scheduled(now + 1.5 * self.period))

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
        if self.cc.grasp != Grasp.TRACK:
            return self._intercept(t, q_from, t_leave, now, held, bend, None)
        for motion in self.ride_motions:
            try:
                return self._intercept(t, q_from, t_leave, now, held, bend, motion)
            except NoPath as e:
                if not str(e).startswith("riding"):
                    raise
                err = e
        raise err

    def _intercept(self, t: TrackState, q_from: np.ndarray, t_leave: float, now: float, held, bend: bool,
                   ride_motion: Motion | None) -> Choice:
        """The approach that meets track t where it will be when the gripper arrives (Refused where that
        lies outside the pick zone or is not certain enough); `bend`: its path bent as gets there soonest, the
        bend searched for the first intercept and kept for the next (they move the target by millimetres).

        grasp = "stop": the belt stands by the arrival (a stop scheduled with the choice where it would not).
        grasp = "track": the tool rides the belt from cc.ride_in_s before the jaws meet the cutting until the
        lift-off (app.planning.follow): the approach ends at the belt's speed over the cutting, the jaws close
        as the tool follows it, and the tool rises straight up by cc.lift as it gives the speed up again."""
        bx, by = self.cfg.belt.pick_x, self.cfg.belt.pick_y
        c = self.cc
        track = ride_motion is not None
        belt, t_stop = held or self.hold(t, now)  # held: hold(t, now), already worked out
        arrive = t_leave + self.lag + 1.5
        asked, bend = bend, bend and self.quiet(belt, now)  # the belt as it runs with this target held
        total_plan, shape, searched = 0.0, None, not bend
        # The valve is told close_s before t_a (app.cell.cycle): the jaws meet the stem at t_a, within a period; the
        # tool keeps the belt's speed a period more before it lifts off.
        dwell = 2 * self.period
        t_a, lift = 1.5, None
        for _ in range(c.intercept_iterations):
            if not track:
                belt, t_stop = self.hold(t, now, stand_by=arrive)
            pred = self.tracks.predict(t.ident, arrive, belt)
            if pred.position_sigma > c.max_sigma:
                raise Refused(f"uncertain: {1000 * pred.position_sigma:.1f} mm at +{arrive - now:.2f} s")
            if not (bx[0] <= pred.xy[0] <= bx[1] and by[0] <= pred.xy[1] <= by[1]):
                raise Refused("outside the pick zone")
            xyz = np.array([pred.xy[0], pred.xy[1], pred.z])
            grasp = layout.grasp_pose(pred.yaw, xyz)
            if track:  # the approach's own end lies back by what the ride-in adds
                rider = follow.Ride(np.asarray(pred.velocity, float), belt, t_leave + self.lag)
                t_lift = lift.duration if lift is not None else 0.2
                window = self._window(t_a, dwell, t_lift)
                grasp[:2, 3] -= follow.offset_at(rider, window, t_a)
            traj, ps, shape = self.approach(q_from, grasp, shape, search=not searched,
                                            motion=ride_motion)
            searched = True
            total_plan += ps
            t_a = traj.duration
            arrive = t_leave + self.lag + t_a
            if track:
                q_g = traj.sample(t_a)[0]
                up = grasp.copy()
                up[2, 3] += c.lift
                lift = ride_motion.plan_to(q_g, self.motion.q(up, q_g))
        length = t.stem_length if math.isfinite(t.stem_length) else self.cfg.insertion.grip_to_stem_end
        if not track:
            return Choice(t, traj, total_plan, length, xyz, q_from, t_leave,
                          t_stop if t_stop is not None and t_stop < arrive else None, now, asked, meet=t_a)
        window = self._window(t_a, dwell, lift.duration)
        q_g = traj.sample(t_a)[0]
        base = JointTrajectory(traj.segments + (PolySegment(q_g[:, None], dwell),) + lift.segments)
        # The last iteration planned for where the cutting is at the one before's arrival: the ride takes the tool
        # the rest of the way, to where it is predicted at this approach's own.
        planned_to = xyz[:2].copy()
        pred = self.tracks.predict(t.ident, arrive, belt)
        if not (bx[0] <= pred.xy[0] <= bx[1] and by[0] <= pred.xy[1] <= by[1]):
            raise Refused("outside the pick zone")
        xyz = np.array([pred.xy[0], pred.xy[1], pred.z])
        rider = follow.Ride(np.asarray(pred.velocity, float), belt, t_leave + self.lag, shift=xyz[:2] - planned_to)
        try:
            ridden = follow.ride(self.model, base, rider, window, self.period)
        except (Unreachable, OutOfLimits) as e:
            raise type(e)(f"riding the belt: {e}") from None
        over = follow.over_limits(self.model, ridden, self.period)
        if over is not None:
            raise NoPath(f"riding the belt: {over}")
        start = t_leave + self.lag
        return Choice(t, ridden, total_plan, length, xyz, q_from, t_leave,
                      t_stop if t_stop is not None and t_stop < arrive else None, now, asked, meet=t_a,
                      ride=(t_leave, start + window[2]), belt=belt)

    def _window(self, t_a: float, dwell: float, t_lift: float) -> tuple[float, float, float, float]:
        """The ride's window in trajectory time: the tool takes up the belt's speed over the approach's last
        cc.ride_in_s (at most most of it), keeps it while the jaws close and gives it up over the lift-off."""
        rise = min(self.cc.ride_in_s, 0.8 * t_a)
        return (t_a - rise, t_a, t_a + dwell, t_a + dwell + t_lift)

    def approach(self, q_from: np.ndarray, grasp: np.ndarray, bend: tuple[float, np.ndarray | None] | None = None,
                 search: bool = False, motion: Motion | None = None
                 ) -> tuple[JointTrajectory, float, tuple[float, np.ndarray | None]]:
        """From the insertion pose up along the stem (from an empty grasp straight up), over the target and down
        to the grasp pose; through higher via points where the direct ones would touch the belt (the wrist
        turns over on the way). (trajectory, compute s, (clearance, bend) of its path): `bend` (clearance, bend)
        from an approach to nearly the same place is used at that clearance only; with `search` the first via
        points planned get the bend that gets through them soonest (one search)."""
        c, err, spent = self.cc, None, 0.0
        motion = motion or self.motion
        pose_from = fk(self.model, q_from)
        # Up along the stem of the cutting just stuck; straight up from the belt where the jaws closed on nothing.
        up = pose_from[:3, 1] if pose_from[2, 1] > 0.5 else np.array([0.0, 0.0, 1.0])
        for clear in CLEARANCES:
            retract = pose_from.copy()
            retract[:3, 3] = pose_from[:3, 3] + up * c.retract * clear
            above = grasp.copy()
            above[2, 3] += c.lift * clear
            try:
                q_r = motion.q(retract, q_from)
                q_above = motion.q(above, q_r)
                w = np.array([q_from, q_r, q_above, motion.q(grasp, q_above)])
                b = bend[1] if bend is not None and bend[0] == clear else None
                if search:
                    t0 = time.perf_counter()
                    b, search = motion.bend(w), False
                    spent += time.perf_counter() - t0
                traj, ps = motion.plan(w, fallback=clear == CLEARANCES[-1], bend=b)
                return traj, ps + spent, (clear, b)
            except Collision as e:
                err = e
        raise err

    def drift(self, c: Choice, now: float) -> float:
        """m between where the choice meets its cutting and where the newest frames predict it then."""
        try:
            pred = self.tracks.predict(c.track.ident, c.t_leave + self.lag + c.meet, c.belt)
        except KeyError:
            return math.inf
        return float(np.linalg.norm(pred.xy - c.xyz[:2]))

    def still_valid(self, planned, now: float) -> bool:
        try:
            cur = self.tracks.predict(planned.ident, now)
        except KeyError:
            return False
        return abs(math.remainder(cur.yaw - planned.yaw, math.tau)) <= self.cc.yaw_replan
