"""The line as it is: a singulated feed, jaws that take their time to close on a stem the belt carries on, and
the grasp on the move. The cell's own parts (detector, tracker, target choice, planner, control loop) against
the twin, the jaws closed by hand on a cutting the belt brings."""

import math

import numpy as np
import pytest

from app import layout
from app.cell.values import Grasp
from app.cli import DEFAULT_WEIGHTS
from app.perception.belt import BeltTimeline
from app.perception.detector import Detector
from app.record.sink import NullSink
from app.sim import cell, cuttings
from app.sim.world import World, WorldConfig, extent_x


@pytest.fixture(scope="module")
def detector():
    return Detector.open(DEFAULT_WEIGHTS)


def test_the_ordered_feed_lays_cuttings_singly_with_clear_belt_between(cfg):
    w = World(cfg, WorldConfig(belt_speed=0.1, unfit=0.0), np.random.default_rng(7))
    w.feed(40)
    w.set_belt(0.0, True)
    on_belt = {}  # each cutting's extent along the belt, in the belt's own coordinate
    for k in range(1, 401):
        w.advance(0.05 * k)
        for p in w.on_belt:
            lo, hi = extent_x(p)
            on_belt.setdefault(p.ident, (lo - w.belt_pos, hi - w.belt_pos))
    laid = sorted(on_belt.values(), reverse=True)
    assert len(laid) >= 8  # 2 m of belt
    gaps = [a[0] - b[1] for a, b in zip(laid, laid[1:], strict=False)]
    assert min(gaps) >= 0.02 - 1e-9 and max(gaps) <= 0.08 + 0.005  # a lay goes down within a step's travel
    assert w.unfit == {}  # none touches another: no crossing by chance


def test_the_twins_cuttings_stand_as_tall_as_the_papers():
    # Table 1: plant height 16.1 cm (σ from the 50 samples' spread), measured as a plant's height is: from the
    # cut end to the tips of the top leaves. The feed's pitch along the belt follows from it.
    rng = np.random.default_rng(11)
    tall = []
    for _ in range(400):
        c = cuttings.sample(rng)
        tall.append(max(float(p.poly[:, 0].max()) for p in c.parts if p.kind != "root"))
    assert np.mean(tall) == pytest.approx(0.161, abs=0.002) and np.std(tall) < 0.012


def test_the_feed_outpaces_the_arm_and_the_report_says_by_how_much(cfg):
    w = World(cfg, WorldConfig(belt_speed=0.1, unfit=0.1), np.random.default_rng(3))
    w.feed(1000)
    w.set_belt(0.0, True)
    w.advance(200.0)
    lay_s = w.lay_travel() / 0.1
    assert 1.8 < lay_s < 3.0  # a 16 cm cutting, its leaves and roots, and 2-8 cm of clear belt, at 0.1 m/s
    assert set(w.unfit) == w.laid_unfit  # ordered: only what the feeder laid unfit


def test_a_command_inside_a_ride_takes_effect_after_it():
    belt = BeltTimeline(0.2, running=True, t0=0.0)
    belt.fixed = 2.0
    belt.command(1.0, False)
    assert belt.commanded(1.5) and not belt.commanded(2.0)
    belt.command(1.2, True, final=True)  # the valve's own switch, as it happened, stays where it was
    assert belt.scheduled(1.1) == [(1.2, True)]


class Line:
    """A twin run with the cycle idle: the test runs the belt and closes the jaws itself."""

    def __init__(self, cfg, detector, tmp_path, seed: int = 3) -> None:
        self.r = cell.TwinRun(cfg, detector, cell.SimConfig(cuttings=4, seed=seed, unfit=0.0), tmp_path)
        self.p = self.r.scheduler.period

    @property
    def now(self) -> float:
        return self.r.scheduler.t - self.p  # the time of the cell's last step: a play now is taken next cycle

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self.r.scheduler.step()
            self.r.cycle.valve.due(self.now)

    def belt(self, running: bool, at: float | None = None) -> None:
        self.r.cycle.belt.command(self.now if at is None else at, running)
        self.r.cycle.valve.due(self.now)

    def target(self, timeout: float = 20.0):
        """The first choice the cell's target choice makes, leaving now."""
        for _ in range(round(timeout / self.p)):
            self.step()
            if round(self.now / self.p) % 25 == 0:
                c = self.r.cycle.targets.choose(self.now, self.r.arm.joints(), self.now + 0.05, set())
                if c is not None:
                    return c
        raise AssertionError("no target came")

    def play(self, choice) -> None:
        """The choice's approach played when it leaves, the belt's timeline final for its ride (as the cycle does)."""
        self.r.cycle.valve.schedule(choice.belt_stop)
        while self.now < choice.t_leave - 0.5 * self.p:
            self.step()
        self.r.arm.play(choice.traj)
        if choice.ride is not None:
            self.r.cycle.belt.fixed = choice.ride[1]

    def close_for(self, choice) -> tuple[bool, bool]:
        """The valve told close_s before the choice's tool meets the cutting, as the cycle tells it."""
        return self.close_at(choice.t_leave + self.p + choice.meet - self.r.cycle.cc.close_s)

    def close_at(self, when: float) -> tuple[bool, bool]:
        """The valve told to close at `when` (a cell step); the jaws' outcome (on a moving belt, held)."""
        while self.now < when - 0.5 * self.p:
            self.step()
        self.r.arm.set_valve("gripper", True)
        grasps = len(self.r.plant.grasps)
        while len(self.r.plant.grasps) == grasps:
            self.step()
        return self.r.plant.grasps[-1]

    def close(self) -> None:
        self.r.close()


def grasp_error_mm(line: Line) -> float:
    x, y, _ = line.r.plant._grasp_err
    return 1e3 * math.hypot(x, y)


def test_a_stem_the_belt_carries_past_the_closing_jaws_is_missed_unless_the_tool_rides_with_it(
        cfg, detector, tmp_path):
    # Without the ride: the tool stands where the cutting will be as the valve switches; the jaws take 0.1 s to
    # meet the stem, which the belt has carried 10 mm on by then, past the jaws' 8 mm half-length.
    line = Line(cfg.with_keys("motion", grasp="stop"), detector, tmp_path / "a")
    try:
        line.belt(True)
        line.step(10)
        c = line.target()
        tg = line.r.cycle.targets
        t_leave, arrive, traj = line.now, line.now + 1.0, None
        for _ in range(3):
            pred = line.r.tracker.predict(c.track.ident, arrive)
            traj = tg.approach(line.r.arm.joints(), layout.grasp_pose(pred.yaw, np.array([*pred.xy, pred.z])))[0]
            arrive = t_leave + tg.lag + traj.duration
        line.r.arm.play(traj)
        line.belt(True)
        moving, held = line.close_at(t_leave + line.p + traj.duration)
        assert moving and not held
    finally:
        line.close()
    # With it: the approach ends at the belt's speed over the cutting and the tool follows it while the jaws close.
    # The belt holds a target only at the pick zone's end: it runs through this grasp.
    line = Line(cfg.with_keys("motion", grasp="track", hold_at=0.95), detector, tmp_path / "b")
    try:
        line.belt(True)
        line.step(10)
        c = line.target()
        assert c.ride is not None and line.r.cycle.cc.grasp == Grasp.TRACK
        line.play(c)
        moving, held = line.close_for(c)
        assert moving and held
        assert grasp_error_mm(line) <= 1.5  # the stem moved 10 mm while the jaws closed; the tool with it
        # The tool rides on and lifts off, and comes to rest: the trajectory ends within the joints' limits.
        line.step(round((c.traj.duration - c.meet) / line.p) + 5)
        assert line.r.cycle.arm.fault() is None and not line.r.arm.busy()
    finally:
        line.close()


class Targets(NullSink):
    def __init__(self) -> None:
        self.arrive: dict[int, float] = {}

    def target(self, stamp, target) -> None:
        self.arrive[target["track"]] = target["arrive_s"]


def test_the_jaws_close_on_the_way_down_and_meet_the_stem_as_the_tool_arrives(cfg, detector, tmp_path):
    # The valve is told close_s before the tool is at the stem: the jaws close as it comes down, meet the stem as
    # it arrives, and the transfer leaves a sensing time later, not close_s later. Each cutting is held and stuck.
    sink = Targets()
    r = cell.TwinRun(cfg.with_keys("motion", grasp="stop"), detector, cell.SimConfig(cuttings=2, seed=3, unfit=0.0),
                     tmp_path, sink=sink)
    try:
        r.start()
        r.until(lambda: r.done() or r.cycle.state == "fault", 120.0)
        cc, p = r.cycle.cc, r.scheduler.period
        planted = [rec for rec in r.cycle.records if rec.outcome == "planted"]
        assert len(planted) == 2 and all(held for _, held in r.plant.grasps)
        for rec in planted:
            # the tool is at the stem two periods after arrive_s (the loop's next cycle, the drives' SYNC)
            waited = rec.t_grasp - (sink.arrive[rec.track] + 2 * p)
            assert 0.0 <= waited <= cc.sense_s + 2 * p < cc.close_s
        assert max(abs(e) for res in r.plant.results for e in res["grasp_error"][:2]) < 0.0015
    finally:
        r.close()


@pytest.mark.parametrize("running", [True, False])
def test_a_belt_that_stops_or_starts_under_a_tracked_grasp_is_followed(cfg, detector, tmp_path, running):
    """The belt's valve switches as the tool rides in: the ride follows the belt's ramp as its timeline says."""
    line = Line(cfg.with_keys("motion", grasp="track", hold_at=0.95), detector, tmp_path)
    try:
        line.belt(True)
        line.step(10)
        c = line.target()
        if not running:  # stopped in the pick zone, to start again as the tool comes down
            while line.r.tracker.predict(c.track.ident, line.now).xy[0] < cfg.belt.pick_x[0] + 0.03:
                line.step()
            line.belt(False)
            line.step(100)
            c = line.target()
        switch = c.t_leave + c.meet - 0.15  # the ramp (0.2 s) spans the jaws' meeting
        line.belt(not running, at=switch)
        c = line.r.cycle.targets.choose(line.now, line.r.arm.joints(), line.now + 0.05, set())
        assert c is not None and c.ride is not None
        line.play(c)
        line.belt(running, at=c.ride[0] + 0.01)  # told inside the ride: it waits for the ride's end
        assert line.r.cycle.belt.scheduled(line.now)[-1][0] == pytest.approx(c.ride[1])
        moving, held = line.close_for(c)
        assert held
        assert grasp_error_mm(line) <= 1.5
        line.step(round((c.traj.duration - c.meet) / line.p) + 5)
        assert line.r.cycle.arm.fault() is None
    finally:
        line.close()


def test_a_transfer_from_a_lift_off_on_the_move_rises_no_higher_than_one_from_the_belt(cfg, arm):
    # A tool that lifted off riding the belt is `lift` above the grasp already: the transfer's lift point counts
    # it, so the cutting is carried no higher (and no slower) than from a grasp on a standing belt.
    from app.cell.cycle import Cycle
    from app.kinematics import ik
    from app.kinematics.fk import fk

    cyc = Cycle(cfg, arm, None, None, None)
    t, cc, length = cyc.transfers, cyc.cc, cfg.insertion.grip_to_stem_end
    grasp = layout.grasp_pose(0.3, layout.pick_zone_points(cfg, 2, 2)[1])
    up = grasp.copy()
    up[2, 3] += cc.lift
    q_g, q_up = ik.ik(arm, grasp), ik.ik(arm, up)
    for tray_cell in (0, 31):
        alpha = t.alpha[tray_cell]
        from_belt = t.waypoints(q_g, tray_cell, length, alpha, 0.0, 1.0)
        lifted = t.waypoints(q_up, tray_cell, length, alpha, 0.0, 1.0, risen=cc.lift)
        lift_z = [fk(arm, w[1])[2, 3] for w in (from_belt, lifted)]
        assert lift_z[1] - up[2, 3] == pytest.approx(0.005) and lift_z[1] < lift_z[0] + 0.006
        riding, _, _, _ = t.plan(q_up, tray_cell, length, risen=cc.lift)
        again, _, _, _ = t.plan(q_up, tray_cell, length)  # the lift counted twice, as before
        assert riding.duration < again.duration


def test_a_ridden_approach_past_the_tools_speed_limit_is_refused(arm):
    # The ride adds the belt's speed to the tool's: a trajectory that stays within the joints' limits but takes
    # the tool past max_tcp_speed is named, as one past a joint's limit is.
    from dataclasses import replace

    from app.planning import follow, planner

    q0 = arm.home
    q1 = q0 + np.radians([40.0, 15.0, -15.0, 0.0, 10.0, 0.0])
    w = np.array([q0, q0 + (q1 - q0) / 3, q0 + 2 * (q1 - q0) / 3, q1])
    fast = replace(arm, max_tcp_speed=10.0)
    within = replace(fast, max_velocity=0.9 * arm.max_velocity, max_acceleration=0.9 * arm.max_acceleration)
    traj = planner.plan(within, w, "topp").trajectory
    assert follow.over_limits(fast, traj, 0.004) is None
    slow = replace(arm, max_tcp_speed=0.05)
    assert "the tool at" in (follow.over_limits(slow, traj, 0.004) or "")
