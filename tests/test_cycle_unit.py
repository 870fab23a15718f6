"""The cycle's state machine on its own: a fake arm that plays each trajectory for its duration and a fake
tracker with cuttings riding the belt, so each rule of the cycle shows in a few steps (the twin's tests run
the same cycle against the real control stack and perception)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from app.cell.assembly import make_cycle
from app.cell.cycle import Phase
from app.cell.traybook import EMPTY, PLANTED, RESERVED, TrayBook
from app.perception.belt import BeltTimeline
from app.perception.tracker import TrackState
from app.sim.cell import shipped_calibration

PERIOD = 0.004


class FakeArm:
    """Plays a trajectory for its duration on the test's clock; valves and faults as the test sets them."""

    def __init__(self, q0: np.ndarray) -> None:
        self.q, self.now, self.until = q0.copy(), 0.0, 0.0
        self.valves: list[tuple[str, bool]] = []
        self.empty = False  # the jaws' closed-on-nothing switch
        self.fault_cause: str | None = None
        self.stopped: list[str] = []  # the controlled stops asked for, with their causes
        self.played = 0

    def play(self, traj) -> None:
        self.until = self.now + traj.duration
        self.q = traj.sample(traj.duration)[0]
        self.played += 1

    def busy(self) -> bool:
        return self.now < self.until

    def joints(self) -> np.ndarray:
        return self.q.copy()

    def set_valve(self, name: str, on: bool) -> None:
        self.valves.append((name, on))

    def gripper_closed_empty(self) -> bool | None:
        return self.empty

    def stop(self, cause: str) -> None:
        """As the loop does: the stop latches as the arm's fault (until the operator's reset clears it)."""
        self.stopped.append(cause)
        self.until = self.now
        self.fault_cause = self.fault_cause or f"stop_request: {cause}"

    def fault(self) -> str | None:
        return self.fault_cause


class FakeTracks:
    """Cuttings on a belt at 50 mm/s while it runs, each known to a fraction of a millimetre."""

    def __init__(self, xs: list[float], y: float, z: float, stem: float) -> None:
        self.belt = BeltTimeline(0.2, running=False)
        cov = np.diag([1e-8, 1e-8, 1e-8, 1e-8])
        self._tracks = {i: TrackState(i, 0.0, np.array([x, y]), np.array([0.05, 0.0]), 0.0, 0.01, cov, 10, 0,
                                      True, z, stem, 0.0002, 0.9, 10, 1.0) for i, x in enumerate(xs)}
        self.retired: list[int] = []
        self.disturbed: list[int] = []

    def tracks(self) -> list[TrackState]:
        return list(self._tracks.values())

    def predict(self, ident: int, stamp: float, belt: BeltTimeline | None = None) -> TrackState:
        t = self._tracks[ident]
        return replace(t, stamp=stamp, xy=t.xy + t.velocity * (belt or self.belt).travel(t.stamp, stamp))

    def retire(self, ident: int) -> list[int]:
        self.retired.append(ident)
        del self._tracks[ident]
        return [ident]

    def disturb(self, ident: int, at: float) -> None:
        self.disturbed.append(ident)

    def cut_end(self, ident: int, stamp: float) -> np.ndarray | None:
        t = self.predict(ident, stamp)
        return t.xy + t.stem_length * np.array([np.cos(t.yaw), np.sin(t.yaw)])


@pytest.fixture
def rig(cfg, arm, tmp_path):
    fake = FakeArm(arm.home + np.array([0.2, 0.0, 0.0, 0.0, 0.0, 0.0]))  # the arm away from home: it homes first
    pick_y = sum(cfg.belt.pick_y) / 2
    tracks = FakeTracks([cfg.belt.pick_x[0] - 0.01, cfg.belt.pick_x[0] - 0.25], pick_y, cfg.belt.height + 0.003,
                        cfg.insertion.grip_to_stem_end)
    book = TrayBook.open(tmp_path / "traybook.json", cfg.tray.rows * cfg.tray.cols)
    cycle = make_cycle(cfg, arm, fake, tracks, book, shipped_calibration().T_base_camera, period=PERIOD)
    return cycle, fake, tracks, book


def _run(cycle, fake: FakeArm, t0: float, until, limit_s: float = 20.0) -> float:
    t = t0
    while t < t0 + limit_s:
        fake.now = t
        cycle.step(t)
        if until():
            return t
        t = round(t + PERIOD, 9)
    raise AssertionError(f"not reached within {limit_s} s: {cycle.state} ({cycle.phase}), {cycle.waiting}")


def test_one_cutting_goes_through_every_phase_with_the_valves_in_order(rig):
    cycle, fake, tracks, book = rig
    cycle.start(0.0)
    # The jaws open and the cylinder in at once; the belt runs from the first step (its valve told there).
    assert cycle.state == "homing" and fake.valves == [("gripper", False), ("push", False)]
    seen = []
    t = _run(cycle, fake, 0.0, lambda: (seen.append(cycle.phase) if not seen or seen[-1] != cycle.phase else None)
             or bool(cycle.records))
    assert [p for p in seen if p != Phase.WAIT] == [Phase.HOMING, Phase.APPROACH, Phase.CLOSING, Phase.TRANSFER,
                                                    Phase.PUSHING, Phase.OPENING, Phase.RELEASED]
    assert [v for v in fake.valves if v[0] != "belt"] == [("gripper", False), ("push", False), ("gripper", True),
                                                          ("push", True), ("gripper", False), ("push", False)]
    closed = fake.valves.index(("gripper", True))
    assert [on for name, on in fake.valves[:closed] if name == "belt"] == [True, False]  # it stands for the grasp
    assert ("belt", True) in fake.valves[closed:]  # and runs again once the jaws hold the cutting
    rec = cycle.records[0]
    assert rec.outcome == "planted" and rec.track == 0 and tracks.retired == [0]  # the most downstream first
    assert book.state[rec.cell] == PLANTED and rec.t_start < rec.t_grasp < rec.t_insert <= t
    assert 0 < rec.lower_bound_s < rec.t_end - rec.t_start


def test_a_grasp_on_nothing_gives_the_cell_back_and_goes_for_the_cutting_once_more(rig):
    cycle, fake, tracks, book = rig
    fake.empty = True
    cycle.start(0.0)
    t = _run(cycle, fake, 0.0, lambda: len(cycle.records) == 1)
    first = cycle.records[0]
    assert first.outcome == "missed" and first.retry and tracks.disturbed == [first.track]
    assert ("gripper", False) in fake.valves and book.state[first.cell] == EMPTY
    t = _run(cycle, fake, t, lambda: len(cycle.records) == 2)
    second = cycle.records[1]
    assert second.track == first.track and second.outcome == "missed"
    assert not second.retry and tracks.disturbed == [first.track]  # retries = 1: not a target again
    assert book.count(RESERVED) == 0 and book.count(PLANTED) == 0


def test_a_fault_before_the_push_gives_the_tray_cell_back(rig):
    cycle, fake, tracks, book = rig
    cycle.start(0.0)
    t = _run(cycle, fake, 0.0, lambda: cycle.phase == Phase.TRANSFER)
    cell = cycle.in_hand.cell
    assert book.state[cell] == RESERVED
    fake.fault_cause = "following_error: joint 2"
    _run(cycle, fake, t, lambda: cycle.state == "fault", 1.0)
    assert book.state[cell] == EMPTY and book.count(RESERVED) == 0


def test_a_pause_takes_effect_between_cuttings(rig):
    cycle, fake, tracks, book = rig
    cycle.start(0.0)
    t = _run(cycle, fake, 0.0, lambda: cycle.phase == Phase.APPROACH)
    cycle.pause()
    t = _run(cycle, fake, t, lambda: bool(cycle.records))
    assert cycle.records[0].outcome == "planted"  # the cutting in hand is finished
    played = fake.played
    with pytest.raises(AssertionError):
        _run(cycle, fake, t, lambda: cycle.phase == Phase.APPROACH, 3.0)
    assert fake.played == played and cycle.state == "paused"
    cycle.resume()
    _run(cycle, fake, t + 3.0, lambda: cycle.phase == Phase.APPROACH, 5.0)
    assert not math.isnan(cycle.records[0].turn)


def test_a_cutting_whose_length_is_uncertain_waits_and_the_cell_takes_the_next(rig):
    # The depth follows the petiole → cut end length one for one: a cutting whose length the frames have not
    # settled is no target (the cell says why), and the next one is taken.
    cycle, fake, tracks, book = rig
    tracks._tracks[0] = replace(tracks._tracks[0], stem_length_sigma=0.002)
    cycle.start(0.0)
    _run(cycle, fake, 0.0, lambda: bool(cycle.records))
    assert cycle.records[0].track == 1 and cycle.targets.refused[0] == "length uncertain"


def test_a_cutting_refused_by_the_planner_is_counted_under_its_kind_not_its_message(rig):
    # The report counts refused cuttings by reason: one name per kind of failure, whatever the numbers in it.
    from app.errors import OutOfLimits

    cycle, fake, tracks, book = rig

    def out_of_limits(t, *args):
        raise OutOfLimits(f"the trajectory takes J3 to {180.0 + t.ident:.2f}°, outside [-70°, 180°]")

    cycle.targets.intercept = out_of_limits
    tracks._tracks[0] = replace(tracks._tracks[0], xy=tracks._tracks[0].xy + [0.03, 0.0])  # in the zone
    assert cycle.choose(0.0, fake.q, 0.1) is None
    assert cycle.targets.refused[0] == "out of the joints' limits"


def test_the_next_approach_is_bent_while_the_arm_is_busy_unless_the_belt_must_stop_during_the_search(rig):
    # While a cutting is carried to the tray the next approach's path is bent as gets there soonest; the cycle's
    # step, which switches the belt's valve, waits on that search, so where the stop that holds the target falls
    # due within it the approach is planned unbent and the stop goes out on time.
    cycle, fake, tracks, book = rig
    searches = []
    for motion in (cycle.motion, *cycle.targets.ride_motions):  # an approach riding the belt plans within less
        motion.bend = lambda w, search=motion.bend: searches.append(w) or search(w)
    tracks._tracks[1] = replace(tracks._tracks[1], xy=tracks._tracks[0].xy - [0.04, 0.03])  # the next one near
    cycle.start(0.0)
    _run(cycle, fake, 0.0, lambda: cycle.phase == Phase.TRANSFER)
    assert cycle._next is not None and cycle._next.bend, cycle.targets.refused
    assert len(searches) == 2  # the transfer's, while the arm went for the cutting, and the next approach's
    (t,) = tracks.tracks()
    now, cc = cycle._now, cycle.cc
    belt = tracks.belt.copy()
    soon = now + 0.5 * cc.bend_s
    belt.command(soon, False)
    cycle.targets.intercept(t, fake.q, now + 1.5, now, (belt, soon), bend=True)
    assert len(searches) == 2
    later = tracks.belt.copy()
    later.command(now + 2 * cc.bend_s, False)
    cycle.targets.intercept(t, fake.q, now + 1.5, now, (later, now + 2 * cc.bend_s), bend=True)
    assert len(searches) == 3


# ---- the cycle's own faults: each through the one fault path -------------------------------------------------

def _stopped_safely(cycle, fake, tracks, cause: str, t: float) -> None:
    assert cycle.state == "fault" and fake.stopped == [cause]  # the controlled stop, with the cause
    assert not tracks.belt.commanded(t) and not tracks.belt.scheduled(t)  # the belt stands
    assert cycle.in_hand is None and cycle.next_target is None and cycle.phase == Phase.NONE


def _reset_and_plant_the_next(cycle, fake, book, t: float) -> None:
    fake.fault_cause = None  # the operator's reset of the loop
    cycle.reset()
    assert cycle.state == "idle"
    n = book.count(PLANTED)
    cycle.start(t)
    assert ("gripper", False) in fake.valves[-3:]  # start opens the jaws, whatever the fault left them at
    _run(cycle, fake, t, lambda: book.count(PLANTED) == n + 1, 30.0)
    assert cycle.state == "running" and book.count(RESERVED) == 0


def test_no_collision_free_transfer_stops_the_cell_records_the_cutting_and_gives_its_cell_back(rig):
    cycle, fake, tracks, book = rig
    transfer = cycle.transfer
    cycle.transfer = lambda *a: None
    cycle.start(0.0)
    t = _run(cycle, fake, 0.0, lambda: cycle.state == "fault")
    cause = "no collision-free transfer to tray cell 0"
    _stopped_safely(cycle, fake, tracks, cause, t)
    rec = cycle.records[-1]
    assert rec.outcome == "fault" and rec.fault == cause and rec.cell == 0
    assert book.state[0] == EMPTY  # nothing went into it
    assert ("push", True) not in fake.valves  # the jaws held the cutting; nothing was pushed
    cycle.transfer = transfer
    _reset_and_plant_the_next(cycle, fake, book, t + 1.0)


def test_no_clear_way_home_is_a_fault_through_the_same_stop(rig):
    from app.errors import Collision

    cycle, fake, tracks, book = rig
    plan_to = cycle.motion.plan_to

    def blocked(q, goal):
        raise Collision("tool", "tray", 0.2, q)

    cycle.motion.plan_to = blocked
    cycle.start(0.0)
    _stopped_safely(cycle, fake, tracks, "no clear way home: tool would touch tray at t = 0.200 s "
                    f"(q = {[round(float(v), 3) for v in fake.q]})", 0.0)
    assert cycle.records == [] and book.count(RESERVED) == 0
    cycle.motion.plan_to = plan_to
    _reset_and_plant_the_next(cycle, fake, book, 0.1)


def test_a_planning_error_mid_cycle_is_a_fault_not_a_crash(rig):
    from app.errors import NoPath

    cycle, fake, tracks, book = rig
    transfer = cycle.transfer

    def stalls(*a):
        raise NoPath("the path stalls at s = 0.41")

    cycle.transfer = stalls
    cycle.start(0.0)
    t = _run(cycle, fake, 0.0, lambda: cycle.state == "fault")
    cause = "planning: the path stalls at s = 0.41"
    _stopped_safely(cycle, fake, tracks, cause, t)
    assert cycle.records[-1].fault == cause and book.state[cycle.records[-1].cell] == EMPTY
    cycle.transfer = transfer
    _reset_and_plant_the_next(cycle, fake, book, t + 1.0)


def test_a_tray_book_that_cannot_be_written_stops_the_cell_and_loses_nothing(rig, monkeypatch):
    import json

    cycle, fake, tracks, book = rig
    save = TrayBook.save
    full = {"on": False}

    def maybe_full(self):
        if full["on"]:
            raise OSError(28, "No space left on device")
        save(self)

    monkeypatch.setattr(TrayBook, "save", maybe_full)
    cycle.start(0.0)
    t = _run(cycle, fake, 0.0, lambda: cycle.phase == Phase.OPENING)
    full["on"] = True  # the disk fills while the jaws open on the first cutting
    t = _run(cycle, fake, t, lambda: cycle.state == "fault")
    cause = "the tray book could not be written: [Errno 28] No space left on device"
    _stopped_safely(cycle, fake, tracks, cause, t)
    rec = cycle.records[-1]
    assert rec.outcome == "planted" and rec.fault == cause  # it went in: the record says so, and why the cell stopped
    assert book.state[rec.cell] == PLANTED  # in memory; the file still has the book before it
    assert json.loads(book.path.read_text())["cells"][rec.cell] == RESERVED
    full["on"] = False
    _reset_and_plant_the_next(cycle, fake, book, t + 1.0)
    on_disk = json.loads(book.path.read_text())["cells"]
    assert on_disk.count(PLANTED) == 2 and on_disk[rec.cell] == PLANTED  # the next write had both


@pytest.mark.parametrize("moved", [0.0, 0.001])
def test_a_next_approach_planned_ahead_is_redone_where_newer_frames_move_its_cutting(rig, moved):
    # The next approach is planned while the cutting in hand is carried to the tray, from the frames seen then. The
    # frames that come meanwhile may put its cutting elsewhere: past [motion] max_drift the approach is planned
    # again from them, else it goes as planned.
    cycle, fake, tracks, book = rig
    tracks._tracks[1] = replace(tracks._tracks[1], xy=tracks._tracks[0].xy - [0.04, 0.03])
    cycle.start(0.0)
    t = _run(cycle, fake, 0.0, lambda: cycle.phase == Phase.TRANSFER)
    planned = cycle._next
    assert planned is not None and planned.track.ident == 1
    tracks._tracks[1] = replace(tracks._tracks[1], xy=tracks._tracks[1].xy + [moved, 0.0])
    _run(cycle, fake, t, lambda: cycle.in_hand is not None and cycle.in_hand.track == 1)
    went_for = np.array(cycle.in_hand.target_xyz)
    if moved > cycle.cc.max_drift:
        assert went_for[0] - planned.xyz[0] == pytest.approx(moved, abs=1e-4)
    else:
        assert np.array_equal(went_for, planned.xyz)


def test_a_cutting_not_yet_a_target_is_held_by_the_belt_while_the_arm_is_busy(rig):
    # The next cutting is still uncertain as the jaws close on this one: no target, so nothing planned a stop for
    # it. The belt holds it at the hold point all the same, and once frames make it certain the arm goes for it.
    cycle, fake, tracks, book = rig
    tracks._tracks[1] = replace(tracks._tracks[1], xy=tracks._tracks[0].xy - [0.20, 0.0], yaw_sigma=0.2)
    cycle.start(0.0)
    t = _run(cycle, fake, 0.0, lambda: cycle.phase == Phase.TRANSFER)
    assert cycle._next is None
    assert [run for _, run in tracks.belt.scheduled(t)][-1:] == [False]  # a stop to come, for it
    tracks._tracks[1] = replace(tracks._tracks[1], yaw_sigma=0.01)  # more frames: certain now
    _run(cycle, fake, t, lambda: cycle.in_hand is not None and cycle.in_hand.track == 1)
    x = tracks.predict(1, cycle._now).xy[0]
    bx = cycle.cfg.belt.pick_x
    assert x <= bx[0] + cycle.cc.hold_at * (bx[1] - bx[0]) + 0.002  # held where a target is held, in reach
