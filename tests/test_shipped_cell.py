"""The composition that ships, as the service runs it: the one assembly under the real-time scheduler (the
control loop and perception on their threads, the cell stepped on the monotonic clock), against the twin
answering from a process of its own as a line's drives and camera do. Asserted is what must hold on a loaded
machine: what the cell did and that it stayed safe, not how fast the machine was."""

from __future__ import annotations

import time

import numpy as np
import pytest

from app import config
from app.cell.traybook import EMPTY, FAILED, PLANTED, RESERVED
from app.cli import DEFAULT_WEIGHTS
from app.control.loop import Mode
from app.control.supervisor import FaultKind
from app.perception.detector import Detector
from app.sim import cell

WALL_LIMIT_S = 240.0  # a loaded 2-core machine detects a frame a second or slower


@pytest.fixture(scope="module")
def detector():
    return Detector.open(DEFAULT_WEIGHTS)


@pytest.fixture
def live(detector, tmp_path):
    cfg = config.load()
    with cell.detector_threads(cfg, threaded=True):
        r = cell.TwinRun(cfg, detector, cell.SimConfig(cuttings=3, seed=3, unfit=0.0), tmp_path, threaded=True)
        try:
            yield r
        finally:
            r.close()


def _stream(r, first: int) -> str:
    """What the stream did since cycle `first` (for a failure's message): its longest gap between cycle starts."""
    due, start, _ = r.cell.loop.timing.window(first, r.cell.loop.timing.count)
    gaps = np.diff(start) / 1e6 if start.size > 1 else np.zeros(1)
    return (f"stream {r.cell.loop.rt_core}: {start.size} cycles, longest gap {gaps.max():.1f} ms, "
            f"{int((gaps > 50).sum())} over 50 ms")


def test_the_shipped_cell_handles_three_cuttings_in_real_time_with_no_fault(live):
    r = live
    r.start()
    wall0, cycles0 = time.monotonic(), r.cell.loop.timing.count
    assert r.until(lambda: r.done() or r.cycle.state == "fault", WALL_LIMIT_S)
    wall = time.monotonic() - wall0
    st = r.cell.loop.status
    assert st.fault is None and r.cycle.state == "running", (st.fault, _stream(r, cycles0))
    rep = r.report()
    # Three handled, stuck or missed, and the cell went on: how many stick follows how stale the detections
    # were. Idle, this machine sticks three of three; with two busy neighbours (a frame detected in over a
    # second) runs have stuck one, two or three. The lockstep runs assert the paper's figures.
    assert rep["handled"] == 3 and rep["planted"] >= 1 and rep["composition"] == "threaded"
    # How upright they went in is not asserted here: it follows how near the jaws closed to the petiole, which
    # follows how stale the detections were, and with two busy neighbours a 2-core machine detects a frame in
    # over a second (two of three went in tilted in one such run). The lockstep runs, at the Jetson's
    # perception latency, assert the paper's upright figure (tests/test_cell.py).
    book = r.book
    assert book.count(PLANTED) == rep["planted"] and book.count(RESERVED) == 0
    # The loop kept its period on its own thread whatever the rest did (a cycle late is counted, not lost).
    cycles = r.cell.loop.timing.count - cycles0
    assert cycles >= 0.9 * wall / r.cell.period


def test_a_camera_lost_mid_transfer_ends_in_the_controlled_stop_with_valves_safe_and_the_cell_given_back(live):
    r = live
    r.start()
    cycles0 = r.cell.loop.timing.count
    assert r.until(lambda: r.cycle.phase == "transfer" or r.cycle.state == "fault", WALL_LIMIT_S)
    assert r.cycle.phase == "transfer", (r.cell.loop.status.fault, _stream(r, cycles0))
    cell_of_cutting = r.cycle.in_hand.cell
    assert r.book.state[cell_of_cutting] == RESERVED
    r.camera.failed = "the camera's cable came loose (test)"
    assert r.until(lambda: r.cycle.state == "fault" and r.cell.loop.status.mode is not Mode.STOPPING, 10.0)
    st = r.cell.loop.status
    assert st.fault.kind is FaultKind.STOP_REQUEST and "camera" in st.fault.message
    assert st.mode is Mode.FAULTED  # the stop ramp ended: the drives hold in quick stop
    assert not st.valves.cylinder_extended and not st.valves.belt_running
    assert st.valves.gripper_closed  # the jaws keep the cutting they hold
    rec = r.cycle.records[-1]  # the cutting in hand, recorded with the cause
    assert rec.cell == cell_of_cutting and rec.outcome == "fault" and "camera" in rec.fault
    # Nothing went into that cell: it is given back; on a loaded machine perception may notice only once the push
    # began, and a cell the cut end went into is marked failed. Never left reserved.
    assert r.book.state[cell_of_cutting] in (EMPTY, FAILED) and r.book.count(RESERVED) == 0
