"""The simulated cell, run like the paper's whole-machine test on a few cuttings: the real detector,
localiser, tracker, IK and planner against the twin."""

import json
import math

import pytest

from app import config
from app.cli import DEFAULT_WEIGHTS
from app.perception.detector import Detector
from app.sim import cell


@pytest.fixture(scope="module")
def detector():
    return Detector.open(DEFAULT_WEIGHTS)


@pytest.fixture(scope="module")
def short_run(detector, tmp_path_factory):
    return cell.run(config.load(), detector, cell.SimConfig(cuttings=2, seed=3), tmp_path_factory.mktemp("a"),
                    progress=False)


def test_a_short_run_sticks_its_cuttings(short_run):
    rep = short_run
    assert rep["handled"] == 2 and rep["planted"] >= 1
    assert rep["depth_ok_pct"] == 100.0 and rep["vertical_ok_pct"] == 100.0
    assert max(rep["grasp_err_mm"].values()) < 3.0  # within the jaws' margin
    assert 0 < rep["lower_bound_s"] < rep["cycle_s"]
    for key in ("cycle_s", "grasp_s", "insert_s", "other_s", "grasp_err_mm", "insert_err_mm", "depth_ok_pct",
                "vertical_ok_pct", "missed_pct", "damage_pct", "per_hour", "lower_bound_s", "planted"):
        assert key in rep


def test_the_same_seed_gives_the_same_report(short_run, detector, tmp_path):
    again = cell.run(config.load(), detector, cell.SimConfig(cuttings=2, seed=3), tmp_path, progress=False)
    assert json.dumps(again, sort_keys=True) == json.dumps(short_run, sort_keys=True)  # NaN-safe equality


def test_a_cutting_that_falls_from_the_gripper_is_counted_and_the_cell_goes_on(detector, tmp_path):
    rep = cell.run(config.load(), detector, cell.SimConfig(cuttings=2, seed=5, drop_probability=1.0), tmp_path,
                   progress=False)
    assert rep["handled"] == 2 and rep["planted"] == 0 and rep["missed_pct"] == 100.0
    assert math.isnan(rep["depth_ok_pct"])  # nothing reached the tray
    book = (tmp_path / "traybook.json").read_text()
    assert '"planted"' not in book and '"reserved"' not in book  # the cells were given back
