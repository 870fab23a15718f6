"""The simulated cell, run like the paper's whole-machine test on a few cuttings: the real detector,
localiser, tracker, IK and planner against the twin."""

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from app import config
from app.cell import report
from app.cli import DEFAULT_WEIGHTS
from app.kinematics.fk import fk
from app.perception.detector import Detector
from app.sim import cell


@pytest.fixture(scope="module")
def detector():
    return Detector.open(DEFAULT_WEIGHTS)


@pytest.fixture(scope="module")
def short_run(detector, tmp_path_factory):
    return cell.run(config.load(), detector, cell.SimConfig(cuttings=2, seed=3, unfit=0.0),
                    tmp_path_factory.mktemp("a"), progress=False)


def test_a_short_run_sticks_its_cuttings(short_run):
    rep = short_run
    assert rep["handled"] == 2 and rep["planted"] >= 1
    assert rep["depth_ok_pct"] == 100.0 and rep["vertical_ok_pct"] == 100.0
    assert max(rep["grasp_err_mm"].values()) < 3.0  # within the jaws' margin
    # the bias lies within the scatter it is the mean of
    assert all(abs(rep["grasp_bias_mm"][k]) <= rep["grasp_err_mm"][k] + 1e-9 for k in "xyz")
    assert 0 < rep["lower_bound_s"] < rep["cycle_s"]
    for key in ("cycle_s", "grasp_s", "insert_s", "other_s", "grasp_err_mm", "insert_err_mm", "depth_ok_pct",
                "vertical_ok_pct", "missed_pct", "damage_pct", "per_hour", "lower_bound_s", "planted"):
        assert key in rep
    assert rep["feed"]["laid"] >= rep["handled"] and rep["feed"]["fit_s"] >= rep["feed"]["lay_s"]


def test_the_feed_bounds_the_pace_by_what_it_lays_fit():
    # A feeder laying every 24 cm of belt on average, at 10 cm/s, lays every 2.4 s while the belt runs; 10 lays
    # (one of them a crossed pair: 11 cuttings), 4 of the cuttings unfit: a fit one every 2.4 · 10 / 7 s at best.
    f = report.feed_figures(11, 4, 10, 0.24, 0.10, chance=1)
    assert f["lay_s"] == pytest.approx(2.4) and f["fit_s"] == pytest.approx(2.4 * 10 / 7)
    assert f["touching_by_chance"] == 1
    assert report.feed_figures(4, 4, 4, 0.24, 0.10)["fit_s"] == math.inf
    assert report.feed_figures(4, 0, 4, None, 0.0)["fit_s"] is None  # a standing belt, stocked by hand


def test_the_same_seed_gives_the_same_report(short_run, detector, tmp_path):
    again = cell.run(config.load(), detector, cell.SimConfig(cuttings=2, seed=3, unfit=0.0), tmp_path, progress=False)
    assert json.dumps(again, sort_keys=True) == json.dumps(short_run, sort_keys=True)  # NaN-safe equality


def test_a_stopped_belt_is_served_by_hand_and_its_cuttings_stuck(detector, tmp_path):
    # The belt still: a cutting laid in the pick zone each time the last was taken.
    cfg = config.load()
    still = replace(cfg, belt=replace(cfg.belt, speed=0.0))
    rep = cell.run(still, detector, cell.SimConfig(cuttings=3, seed=0, time_limit=60.0, unfit=0.0), tmp_path,
                   progress=False)
    assert rep["handled"] == 3 and rep["planted"] == 3 and rep["passed_unpicked"] == 0
    assert max(rep["grasp_err_mm"].values()) < 3.0


def test_a_cutting_that_falls_from_the_gripper_is_counted_and_the_cell_goes_on(detector, tmp_path):
    rep = cell.run(config.load(), detector, cell.SimConfig(cuttings=2, seed=5, drop_probability=1.0, unfit=0.0),
                   tmp_path, progress=False)
    assert rep["handled"] == 2 and rep["planted"] == 0 and rep["missed_pct"] == 100.0
    assert math.isnan(rep["depth_ok_pct"])  # nothing reached the tray
    book = (tmp_path / "traybook.json").read_text()
    assert '"planted"' not in book and '"reserved"' not in book  # the cells were given back


def _until(c: cell.TwinRun, cond, limit_s: float) -> bool:
    end = c.t + limit_s
    while c.t < end:
        c.step()
        if cond():
            return True
    return False


def test_pause_holds_between_cuttings_and_a_full_tray_waits_for_tray_replaced(detector, tmp_path):
    from dataclasses import replace

    base = config.load()
    cfg = replace(base, tray=replace(base.tray, rows=1, cols=2))  # a two-cell tray fills after two cuttings
    c = cell.TwinRun(cfg, detector, cell.SimConfig(cuttings=3, seed=4, unfit=0.0), tmp_path)
    try:
        cy = c.cycle
        c.start()
        assert _until(c, lambda: len(cy.records) == 1, 30.0)
        cy.pause()
        assert _until(c, lambda: cy.state == "paused" and cy.phase in ("released", "wait"), 10.0)
        held_at = len(cy.records)
        assert not _until(c, lambda: cy.phase == "approach", 4.0)  # paused: no new cutting is started
        assert len(cy.records) == held_at
        cy.resume()
        assert _until(c, lambda: cy.waiting.startswith("tray full"), 40.0)
        planted = [r for r in cy.records if r.outcome == "planted"]
        assert c.book.full and len(planted) == 2
        assert not _until(c, lambda: cy.phase == "approach", 3.0)  # a full tray: nothing more is picked
        tray = c.book.tray_id
        cy.tray_replaced()
        assert c.book.tray_id == tray + 1 and not c.book.full
        assert _until(c, lambda: any(r.outcome == "planted" for r in cy.records[len(planted):]), 30.0)
        assert cy.records[-1].cell == 0  # the new tray's first cell
    finally:
        c.close()


def test_a_grasp_that_closes_on_nothing_is_counted_the_jaws_rise_clear_and_the_cell_goes_on(detector, tmp_path):
    # A finger pushes every cutting aside as the jaws close: each grasp, and each second try, closes on nothing.
    c = cell.TwinRun(config.load(), detector, cell.SimConfig(cuttings=2, seed=0, nudge_probability=1.0,
                                                             unfit=0.0), tmp_path)
    played = []
    play = c.arm.play
    c.arm.play = lambda traj: (played.append((len(c.cycle.records), traj)), play(traj))[1]
    try:
        c.start()
        assert _until(c, c.done, 60.0)
        rep = c.report()
    finally:
        c.close()
    assert rep["handled"] == 2 and rep["planted"] == 0 and rep["missed_pct"] == 100.0
    # The first was gone for twice, then the cell went on to the next (the run ends at its first miss).
    recs = c.cycle.records
    assert [r.outcome for r in recs] == ["missed"] * 3 and recs[0].track == recs[1].track != recs[2].track
    assert rep["retried"] == 1
    book = (tmp_path / "traybook.json").read_text()
    assert '"planted"' not in book and '"reserved"' not in book  # the cells were given back
    # From the empty grasp the open jaws first rise straight up, not along the belt past the cutting.
    traj = next(t for n, t in played if n == 1)
    ts = np.linspace(0.0, traj.duration, 400)
    tcp = np.array([fk(c.model, q)[:3, 3] for q in traj.sample_many(ts)[0]])
    rising = tcp[: int(np.argmax(tcp[:, 2] >= tcp[0, 2] + 0.7 * c.cycle.cc.retract))]
    # within the jaws' margin each side of the stem (12.5 mm open about a 6.4 mm stem)
    assert len(rising) > 1 and np.linalg.norm(rising[:, :2] - tcp[0, :2], axis=1).max() < 0.003


def test_a_cutting_pushed_aside_by_the_jaws_is_found_again_and_stuck(detector, tmp_path):
    c = cell.TwinRun(config.load(), detector, cell.SimConfig(cuttings=2, seed=0, nudge_probability=1.0,
                                                             unfit=0.0), tmp_path)
    try:
        c.start()
        assert _until(c, lambda: len(c.cycle.records) == 1, 30.0)  # the first grasp pushed it aside
        c.world.wc = replace(c.world.wc, nudge_probability=0.0)
        assert _until(c, c.done, 60.0)
        rep = c.report()
    finally:
        c.close()
    recs = c.cycle.records
    assert [r.outcome for r in recs] == ["missed", "planted", "planted"] and recs[0].track == recs[1].track
    assert rep["handled"] == 2 and rep["planted"] == 2 and rep["missed_pct"] == 0.0 and rep["retried"] == 1
    assert rep["depth_ok_pct"] == 100.0


def test_the_cell_holds_the_belt_for_a_cutting_it_cannot_reach_in_time_and_none_passes_unpicked(detector, tmp_path):
    # Cuttings laid closer than the arm takes them (2 cm of clear belt between them: one every 2.2 s of running
    # belt): the belt is the buffer, and the cell runs it.
    cfg = config.load()
    cfg = cfg.with_keys("grading", enabled=False)
    sc = cell.SimConfig(cuttings=4, seed=1, feed_clear=(0.02, 0.02), unfit=0.0)
    c = cell.TwinRun(cfg, detector, sc, tmp_path)
    stood = []
    try:
        c.start()
        while not c.done() and c.t < 60.0:
            c.step()
            if not c.cycle.belt.commanded(c.t):
                stood.append(c.t)
        rep = c.report()
    finally:
        c.close()
    assert rep["belt_stops"] >= 1 and len(stood) * 0.004 > 0.5  # it stood, for more than half a second
    assert rep["handled"] == 4 and rep["planted"] == 4 and rep["missed_pct"] == 0.0
    assert rep["passed_unpicked"] == 0 and rep["refused"] == {}
    assert max(rep["grasp_err_mm"].values()) < 3.0  # through the stops and starts: within the jaws' margin


def test_a_cutting_the_cell_refuses_rides_off_the_belt_and_the_report_says_why(detector, tmp_path):
    cfg = config.load()
    c = cell.TwinRun(cfg, detector, cell.SimConfig(cuttings=2, seed=2, unfit=0.0), tmp_path)
    w = c.world
    first = max(w.on_belt, key=lambda p: p.x)  # the most downstream: laid beyond the pick zone's far side
    w.on_belt[w.on_belt.index(first)] = replace(first, y=first.y + (cfg.belt.pick_y[1] - cfg.belt.pick_y[0]))
    try:
        c.start()
        assert _until(c, lambda: c.done() and c.plant.passed(c.plant.world_time()) >= 1, 90.0)
        rep = c.report()
    finally:
        c.close()
    assert rep["passed_unpicked"] == 1 and rep["refused"] == {"outside the pick zone": 1}
    assert rep["planted"] == 2
