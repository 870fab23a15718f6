"""A run of the cell on the twin: the twin's parts (app.sim.plant) into the cell's one assembly
(app.cell.assembly), under either scheduler (app.cell.schedule), until N cuttings were handled.

The cell computes with the calibration files `python -m calib sim` made of the twin's true camera, as a line
cell computes with its own: the twin renders through the true one.
"""

from __future__ import annotations

import contextlib
import logging
import math
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from app import calibration
from app.cell import report
from app.cell.assembly import Calibration, Cell, Parts
from app.cell.cycle import RUNNING
from app.cell.report import fate_figures, feed_figures, grading_figures
from app.cell.schedule import SAFE_STOP_S, Lockstep, RealTime, at_rest
from app.config import CellConfig
from app.errors import CellError
from app.record.sink import Sink
from app.sim.plant import SimConfig, TwinPlant, TwinProcess

__all__ = ["SimConfig", "TwinRun", "detector_threads", "run", "twin_parts"]

log = logging.getLogger("sim")


def twin_parts(plant: TwinPlant | TwinProcess) -> Parts:
    return Parts(source=plant.source, bus=plant.bus, clock=plant.clock, booting=plant.booting,
                 close=plant.close, control=plant.control)


def shipped_calibration() -> Calibration:
    return Calibration(calibration.load_camera(), calibration.load_handeye().T_base_camera)


SIM_MARK = ".cuttage-sim"  # in a work folder the twin made: its tray book is the twin's to replace


class WorkdirTaken(CellError, ValueError):
    """A work folder holding a tray book the twin did not make (a line's data folder, say)."""


def fresh_book(workdir: Path) -> None:
    """Make way for a fresh tray in workdir: remove the tray book only where the twin made the folder's book
    (its mark is there); a tray book of anyone else's is refused, never deleted."""
    book, mark = workdir / "traybook.json", workdir / SIM_MARK
    if (book.exists() or book.is_symlink()) and not mark.exists():
        raise WorkdirTaken(f"{workdir} holds a tray book the simulated cell did not make ({book}); "
                           "give --workdir a folder of its own (the twin starts a fresh tray there)")
    workdir.mkdir(parents=True, exist_ok=True)
    mark.write_text("a work folder of python -m app run: its traybook.json is the simulated cell's\n",
                    encoding="utf-8")
    book.unlink(missing_ok=True)


class TwinRun:
    """The twin plant, the assembled cell on it and its scheduler. `threaded`: in real time, as the service runs
    it; else lockstep on simulated time. `fresh`: start from an empty tray book (the file made by an earlier
    run of the twin in workdir, never another: `fresh_book`)."""

    def __init__(self, cfg: CellConfig, detector, sc: SimConfig, workdir: Path, sink: Sink | None = None,
                 fresh: bool = True, threaded: bool = False, calib: Calibration | None = None) -> None:
        self.cfg, self.sc, self.threaded = cfg, sc, threaded
        # In real time the twin answers from a process of its own, as a line's drives and camera do.
        self.plant = TwinProcess(cfg, sc) if threaded else TwinPlant(cfg, sc)
        self.world = getattr(self.plant, "world", None)  # lockstep only: tests may change it as it runs
        self.camera = self.plant.source
        try:
            if sink is not None and not threaded:  # the recording holds the truth of every frame, a labeller's answer
                self.camera.truth_sink = sink
                sink.simulated_clock()
            if fresh:
                fresh_book(workdir)
            self.cell = Cell(cfg, twin_parts(self.plant), detector, calib or shipped_calibration(), workdir, sink)
        except BaseException:
            self.plant.close()
            raise
        self.model = self.cell.model
        self.arm = self.cell.arm
        self.scheduler = RealTime(self.cell) if threaded else Lockstep(
            self.cell, self.plant, sc.frame_rate, sc.perception_latency)
        self.cycle, self.book, self.tracker = self.cell.cycle, self.cell.book, self.cell.tracker
        self._t0 = 0.0
        # Lockstep: per true cutting that rode off untaken, what the cell said of it: (rejected or refused, why).
        self.fates: dict[int, tuple[str, str]] = {}
        self._mapped: set[int] = set()

    @property
    def t(self) -> float:
        """The cell's time since the run began (s)."""
        return self.scheduler.t - self._t0

    def start(self) -> None:
        """The operator's start: the world's clock runs from here (real time), the cell homes and runs."""
        if self.threaded:
            self.plant.start_world()
            self._t0 = self.scheduler.t
        self.cycle.start(self.scheduler.t)

    def step(self) -> None:
        self.scheduler.step()
        self._map_due()

    def _map_due(self) -> None:
        # Not by count: a track counted as it left is taken back where a later one proves it of the same cutting.
        if self.world is not None and not self._mapped.issuperset(self.cycle.zone.left_xy):
            self._map_left()

    def _map_left(self) -> None:
        """Tracks that just left the pick zone untaken, to the true cutting at their place (the world still has
        it: the belt's end is further on)."""
        c = self.cycle
        for ident, xy in c.zone.left_xy.items():
            if ident in self._mapped:
                continue
            self._mapped.add(ident)
            bh = self.cfg.belt.height
            near = [(float(np.hypot(*(p.petiole(bh)[:2] - np.array(xy)))), p.ident) for p in self.world.on_belt]
            d, true = min(near, default=(math.inf, -1))
            if d <= 0.015 and true not in self.fates:
                z = c.zone
                fate = ("rejected", z.rejected[ident]) if ident in z.rejected else ("refused", z.left[ident])
                self.fates[true] = fate

    def handled(self) -> int:
        """Cuttings gone for (a miss gone for again counts once)."""
        return len({r.track for r in self.cycle.records})

    def done(self) -> bool:
        # A last cutting whose grasp missed ends the run there: it counts as missed, not gone for again.
        return self.handled() >= self.sc.cuttings or self.plant.world_time() >= self.sc.time_limit

    def until(self, cond, limit_s: float) -> bool:
        def due() -> bool:
            self._map_due()
            return cond()

        return self.scheduler.run_until(due, limit_s)

    def progress_line(self) -> str:
        c = self.cycle
        return (f"t {self.plant.world_time():6.1f} s  handled {self.handled()}/{self.sc.cuttings}  "
                f"phase {c.phase:<9} tracks {len(self.tracker.tracks())} {c.waiting:<12}")

    def report(self) -> dict:
        t_end = self.plant.world_time()
        rep = report.figures(self.cycle.records, self.plant.results, self.cfg, t_end, self.plant.passed(t_end),
                             self.cycle.zone.left, self.cycle.zone.rejected)
        rep["belt_stops"] = self.cycle.valve.stops
        rep["fault"] = self.cycle.fault  # the cause the run ended on, or None
        if self.world is not None:
            planted = {r["ident"] for r in self.plant.results}
            rep["grading"] = grading_figures(self.world.unfit, planted, self.world.fell, self.fates)
            w = self.world
            rep.update(fate_figures(w.unfit, w.fell, self.fates, self.plant.grasps))
            rep["feed"] = feed_figures(w.fed, len(w.unfit), w.lays, w.lay_travel(), self.cfg.belt.speed,
                                      len(set(w.unfit) - w.laid_unfit))
        rep["composition"] = "threaded" if self.threaded else "lockstep"
        if self.threaded:
            rep["frames_kept"] = self.plant.source.kept()  # of the camera's, by the perception thread
        return rep

    def close(self) -> None:
        self.scheduler.close()


def run(cfg: CellConfig, detector, sc: SimConfig, workdir: Path, progress: bool = True,
        sink: Sink | None = None, threaded: bool = False, calib: Calibration | None = None) -> dict:
    """Run the twin until sc.cuttings cuttings were handled (stuck or missed); the report's figures (with
    `wall_s` for a threaded run). calib: what the cell computes with (default: the shipped files)."""
    with detector_threads(cfg, threaded):
        return _run(cfg, detector, sc, workdir, progress, sink, threaded, calib)


@contextlib.contextmanager
def detector_threads(cfg: CellConfig, threaded: bool) -> Iterator[None]:
    """In real time, the detector's CPU threads as the service sets them (service.detector_threads: a core
    left to the control loop); the caller's again afterwards."""
    import torch

    from app.service import settings as service_settings

    before = torch.get_num_threads()
    if threaded:
        torch.set_num_threads(service_settings.from_config(cfg).detector_threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _run(cfg: CellConfig, detector, sc: SimConfig, workdir: Path, progress: bool, sink: Sink | None,
         threaded: bool, calib: Calibration | None = None) -> dict:
    r = TwinRun(cfg, detector, sc, workdir, sink, threaded=threaded, calib=calib)
    wall0 = time.monotonic()
    try:
        r.start()
        tty = progress and sys.stderr.isatty()
        last = 0.0

        def done() -> bool:
            nonlocal last
            if progress and r.cycle.state == RUNNING:
                now = time.monotonic()
                if tty:
                    sys.stderr.write("\r" + r.progress_line())
                elif now - last >= 5.0:  # a log file gets a line every few seconds, not every step
                    sys.stderr.write(r.progress_line() + "\n")
                    last = now
            return r.done() or r.cycle.state == "fault"

        # Simulated time is bounded by sc.time_limit; wall time too, where the world runs slower than it.
        try:
            r.until(done, sc.time_limit / (1.0 if not threaded else 0.1))
            if r.cycle.state == "fault":  # the run ends once the controlled stop has: the arm at rest, valves safe
                r.until(lambda: at_rest(r.cell.loop.status), SAFE_STOP_S)
        except Exception as e:  # the cell's own code failed: the controlled stop first, then the error
            st = r.scheduler.safe_stop(f"the cell failed: {type(e).__name__}: {e}")
            log.error("the cell failed (%s); controlled stop: %s, valves %s", e, st.mode.value, st.valves)
            raise
        if tty:
            sys.stderr.write("\n")
        rep = r.report()
    finally:
        r.close()
    if threaded:
        rep["wall_s"] = time.monotonic() - wall0
    return rep
