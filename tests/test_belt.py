"""The belt as the cell runs it: stops and starts the tracker predicts through, and the stop that holds a
target in reach."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.perception.belt import BeltTimeline
from app.perception.localize import CuttingObservation, WorldPoint
from app.perception.tracker import Tracker, TrackerConfig

SPEED, RAMP = 0.05, 0.2


def test_travel_counts_the_ramps_of_a_stop_and_a_start():
    b = BeltTimeline(RAMP, running=True)
    b.command(1.0, False)
    b.command(3.0, True)
    assert b.travel(0.0, 1.0) == pytest.approx(1.0)
    assert b.travel(1.0, 3.0) == pytest.approx(RAMP / 2)  # ramping down: half the ramp's time at full speed
    assert b.travel(3.0, 4.0) == pytest.approx(1.0 - RAMP / 2)
    assert b.gain(2.0) == 0.0 and b.gain(3.1) == pytest.approx(0.5)
    assert b.travel(4.0, 0.0) == pytest.approx(-b.travel(0.0, 4.0))


def test_a_stop_for_a_distance_leaves_the_belt_standing_that_far_on():
    b = BeltTimeline(RAMP, running=True)
    t_stop = b.stop_for(0.0, 0.5)
    b.command(t_stop, False)
    assert b.travel(0.0, 100.0) == pytest.approx(0.5, abs=1e-6)
    assert b.stop_for(0.0, 0.01) == 0.0  # too late to stop in time: stop now
    assert math.isinf(BeltTimeline(RAMP, running=False).stop_for(0.0, 0.5))  # standing already


def test_a_later_command_takes_back_what_was_scheduled():
    b = BeltTimeline(RAMP, running=True)
    b.command(5.0, False)  # a stop for a target...
    b.command(2.0, True)  # ...taken back when the jaws hold it earlier
    assert b.scheduled(0.0) == [(2.0, True)] and b.travel(0.0, 10.0) == pytest.approx(10.0)
    b.forget_before(3.0)
    assert b.scheduled(-1.0) == [] and b.commanded(3.0)


def _obs(xy: np.ndarray, stamp: float, rng: np.random.Generator) -> CuttingObservation:
    cov = np.diag([0.0004**2, 0.0004**2, 0.0007**2])
    p = WorldPoint(np.array([*(xy + rng.normal(0, 0.0004, 2)), 0.2024]), cov, 0, 0.9, (0.0, 0.0), "fused", 49)
    e = WorldPoint(np.array([xy[0] - 0.04, xy[1], 0.2024]), cov, 1, 0.9, (0.0, 0.0), "fused", 49)
    return CuttingObservation(p, math.pi, 0.01, e, stamp)


def test_tracks_stay_certain_through_a_stop_and_a_start_and_predict_across_a_scheduled_one():
    rng = np.random.default_rng(0)
    truth = BeltTimeline(RAMP, running=True)  # the belt as it moves
    belt = BeltTimeline(RAMP, running=True)  # as the cell commands it, shared with the tracker
    tracker = Tracker(TrackerConfig(belt_speed_prior=SPEED), belt)
    starts = [np.array([-0.10, 0.32]), np.array([0.0, 0.33])]
    for cmd_t, run in ((2.0, False), (4.0, True)):
        truth.command(cmd_t, run)
        belt.command(cmd_t, run)
    idents = None
    for k in range(31):  # 6 s at 5 Hz: running, standing 2 s, running again
        t = 0.2 * k
        obs = [_obs(s + np.array([SPEED * truth.travel(0.0, t), 0.0]), t, rng) for s in starts]
        tracks = tracker.update(obs, t)
        if k == 5:
            idents = sorted(tr.ident for tr in tracks)
        if k == 18:  # standing: the tracks know it, and are as sure as the frames make them
            assert all(np.linalg.norm(tr.velocity) > 0.04 for tr in tracks)  # the belt's full speed, kept
            assert all(tr.position_sigma < 0.001 for tr in tracks)
    assert sorted(tr.ident for tr in tracker.tracks()) == idents  # the same tracks, none born again
    # A stop scheduled ahead: the prediction stands where the belt will.
    t_now = 6.0
    t_stop = belt.stop_for(t_now, 1.0)
    belt.command(t_stop, False)
    truth.command(t_stop, False)
    for s, tr in zip(sorted(starts, key=lambda v: v[0]), sorted(tracker.tracks(), key=lambda x: x.xy[0]),
                     strict=True):
        pred = tracker.predict(tr.ident, t_now + 5.0)
        where = s[0] + SPEED * truth.travel(0.0, t_now + 5.0)
        assert abs(pred.xy[0] - where) < 0.001 and pred.position_sigma < 0.002


def test_the_cut_end_is_placed_from_its_own_sightings_not_from_a_petiole_seen_astray():
    # Leaves over the petiole shift its box 1.5 mm up the stem, and a further millimetre from frame to frame; the
    # cut end is seen to a fifth of a millimetre. Through a stop and a start, where the cut end lies when the jaws
    # close (what the depth needs, against where the tool is) is known to that fifth.
    rng = np.random.default_rng(3)
    truth = BeltTimeline(RAMP, running=True)
    belt = BeltTimeline(RAMP, running=True)
    tracker = Tracker(TrackerConfig(belt_speed_prior=SPEED), belt)
    for cmd_t, run in ((2.0, False), (3.0, True)):
        truth.command(cmd_t, run)
        belt.command(cmd_t, run)
    end0 = np.array([-0.14, 0.32])  # the cut end; the petiole 40 mm along +x from it, the stem along the belt
    cov = np.diag([0.0004**2, 0.0004**2, 0.0007**2])
    for k in range(26):
        t = 0.2 * k
        end = end0 + np.array([SPEED * truth.travel(0.0, t), 0.0])
        pet = end + np.array([0.040 + 0.0015 + rng.uniform(-0.001, 0.001), 0.0])
        p = WorldPoint(np.array([*pet, 0.2024]), cov, 0, 0.9, (0.0, 0.0), "fused", 49)
        e = WorldPoint(np.array([*(end + rng.normal(0, 0.0002, 2)), 0.2024]), cov, 1, 0.9, (0.0, 0.0), "fused", 49)
        tracker.update([CuttingObservation(p, math.pi, 0.01, e, t)], t)
    (tr,) = tracker.tracks()
    t_close = 5.3
    where = end0[0] + SPEED * truth.travel(0.0, t_close)
    assert abs(tracker.cut_end(tr.ident, t_close)[0] - where) < 0.0003
    assert tracker.cut_end(tr.ident + 1, t_close) is None


def test_the_cut_end_is_placed_by_its_own_motion_where_the_petiole_s_box_creeps():
    # Leaves slide off the petiole as the cutting rides on: its box creeps 0.3 mm a frame along the stem, so the
    # track's velocity runs 1.5 mm/s ahead of the belt's. Moved on at that velocity, sightings of the cut end from
    # seconds before would put it millimetres off; by their own motion it is placed to a third of a millimetre,
    # where one sighting in five is another stem's end 6 mm off.
    rng = np.random.default_rng(5)
    belt = BeltTimeline(RAMP, running=True)
    tracker = Tracker(TrackerConfig(belt_speed_prior=SPEED), belt)
    end0 = np.array([-0.14, 0.32])
    cov = np.diag([0.0004**2, 0.0004**2, 0.0007**2])
    for k in range(26):
        t = 0.1 * k
        end = end0 + np.array([SPEED * t, 0.0])
        pet = end + np.array([0.040 + 0.0003 * k, 0.0])
        seen = end + rng.normal(0, 0.0002, 2) + (np.array([-0.006, 0.0]) if k % 5 == 2 else 0.0)
        p = WorldPoint(np.array([*pet, 0.2024]), cov, 0, 0.9, (0.0, 0.0), "fused", 49)
        e = WorldPoint(np.array([*seen, 0.2024]), cov, 1, 0.9, (0.0, 0.0), "fused", 49)
        tracker.update([CuttingObservation(p, math.pi, 0.01, e, t)], t)
    (tr,) = tracker.tracks()
    assert tr.velocity[0] > SPEED + 0.001  # the petiole's creep: the track runs ahead of the belt
    t_close = 2.8
    assert abs(tracker.cut_end(tr.ident, t_close)[0] - (end0[0] + SPEED * t_close)) < 0.0003
