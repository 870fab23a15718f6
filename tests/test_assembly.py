"""The cell assembled once from parts: the twin hands in its drives, camera and world; start and stop paths
close what they opened, in reverse order, with the drives disabled."""

from __future__ import annotations

import pytest

from app import config
from app.cell.assembly import Cell, StartError
from app.cell.schedule import Lockstep, RealTime
from app.control.cia402 import State
from app.control.loop import Mode
from app.sim.cell import shipped_calibration, twin_parts
from app.sim.plant import SimConfig, TwinPlant


class NoDetector:
    """Start and stop paths need no detections."""

    def detect(self, rgb):
        return []


@pytest.fixture(scope="module")
def cfg():
    return config.load()


def test_a_drive_that_will_not_enable_leaves_no_thread_running_and_no_drive_enabled(cfg, tmp_path):
    plant = TwinPlant(cfg, SimConfig(unfit=0.0), threaded=True)
    cell = Cell(cfg, twin_parts(plant), NoDetector(), shipped_calibration(), tmp_path)
    plant.drives.lose_link(2)  # J3's connector comes loose after boot: it never reports Operation Enabled
    with pytest.raises(StartError, match="drives"):
        RealTime(cell)
    assert not cell.loop.running  # the control thread ended
    assert plant.bus._is_shutdown and plant.drives.wire._is_shutdown  # the plant's parts closed after it
    others = [d for j, d in enumerate(plant.drives.drives) if j != 2]
    assert all(d.state is not State.OPERATION_ENABLED for d in others)


def test_a_failed_boot_closes_nothing_it_did_not_open_and_says_which_node(cfg, tmp_path):
    plant = TwinPlant(cfg, SimConfig(unfit=0.0), threaded=False)
    plant.drives.lose_link(0)
    plant.drives.step()  # the cut takes effect before the master's boot
    try:
        with pytest.raises(StartError, match="CAN: .*1"):
            Cell(cfg, twin_parts(plant), NoDetector(), shipped_calibration(), tmp_path)
    finally:
        plant.close()
    assert not (tmp_path / "traybook.json").exists()  # nothing written for a cell that never started


def test_the_lockstep_cell_enables_holds_and_steps_at_the_control_period(cfg, tmp_path):
    plant = TwinPlant(cfg, SimConfig(unfit=0.0), threaded=False)
    cell = Cell(cfg, twin_parts(plant), NoDetector(), shipped_calibration(), tmp_path)
    sched = Lockstep(cell, plant, frame_rate=5.0, latency=0.06)
    try:
        assert cell.loop.status.mode is Mode.HOLDING
        assert cell.cycle.model_period == cell.period == cell.control.period
        sched.run_until(lambda: False, 0.5)
        assert sched.t == pytest.approx(0.5, abs=cell.period)
        assert cell.loop.status.fault is None
        assert plant.source._seq == 3  # frames at 0, 0.2 and 0.4 s of cell time
    finally:
        sched.close()
    assert plant.bus._is_shutdown
