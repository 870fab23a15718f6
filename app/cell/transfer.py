"""The transfer into a tray cell: per cell the steepest inclination that reaches it clear of the tray, the
turns about the vertical ranked by how soon they get there, and the plan of the fastest clear one."""

from __future__ import annotations

import logging
import math
from dataclasses import replace

import numpy as np

from app import layout
from app.cell.motion import Motion
from app.cell.targets import CLEARANCES
from app.cell.values import CycleConfig
from app.config import CellConfig
from app.errors import PlanningError
from app.kinematics.fk import fk
from app.planning import topp
from app.planning.collision import Collision
from app.planning.trajectory import JointTrajectory

log = logging.getLogger("cell")

# Turns of the insertion about the vertical (layout.insertion_pose): upright, the cutting does not mind how
# it is turned about its stem (leaning, its lean turns too), and the right turn spares the wrist: on average
# the transfer is about 0.12 s shorter and the approach after it 0.05 s. Beyond ±90° the wrist would lead.
TURNS = np.radians(np.arange(-90.0, 91.0, 10.0))
RANKED = 3  # clear candidates kept; the first is nearly always planned clear from where the jaws closed
# m: turns ranked for a stem this much longer or shorter still rank the same (the jaws know it better once closed)
RANKED_LENGTH = 0.005
# m the lift point lies at least above where the transfer starts: a tool that lifted off riding the belt
# (grasp = "track") is most of the way up already
MIN_RISE = 0.005

# (cell, inclination, stem length) the ranking was made for, and its (turn, clearance, bend) candidates, best first.
Ranked = tuple[tuple[int, float, float], list[tuple[float, float, np.ndarray | None]]]


class Transfers:
    def __init__(self, cfg: CellConfig, cc: CycleConfig, motion: Motion) -> None:
        self.cfg, self.cc, self.motion = cfg, cc, motion
        self.model = motion.model
        self._cells = layout.tray_cells(cfg)
        self.alpha = self._inclinations()  # per tray cell

    def alphas_from(self, alpha: float) -> list[float]:
        """alpha, then 5° less at a time, down to 5° inside the accepted range."""
        lo = self.cfg.insertion.inclination_range[0] + math.radians(5)
        out = [alpha]
        while out[-1] - math.radians(5) >= lo - 1e-9:
            out.append(out[-1] - math.radians(5))
        return out

    def _inclinations(self) -> list[float]:
        """Per tray cell, the steepest inclination (the configured one first, then 5° less at a time, not
        below 5° inside the accepted range) whose insertion and pre-insertion poses are reachable and clear
        of the tray unturned: over the far cells the forearm would reach down into the tray at 90°. Some
        turns would let it in upright there, but only by a wrist's detour that costs more time than the
        lean."""
        out = []
        for i, cell in enumerate(self._cells):
            for alpha in self.alphas_from(self.cfg.insertion.inclination):
                poses = [layout.insertion_pose(self.cfg, cell, alpha, lift) for lift in (self.cc.approach, 0.0)]
                if self.motion.clear(poses, self.model.home):
                    out.append(alpha)
                    break
            else:
                raise ValueError(f"tray cell {i}: no inclination in the accepted range reaches it clear of the tray")
        return out

    # Planning.
    def waypoints(self, q: np.ndarray, cell: int, stem_length: float, alpha: float, turn: float,
                  clear: float, risen: float = 0.0) -> np.ndarray:
        """Grasp → lift → above the cell → inserted, the via points `clear` times the configured heights; `risen`:
        m the tool at q is above the grasp already (a lift-off on the move), which the lift point counts."""
        c, cell_xyz = self.cc, self._cells[cell]
        lift_pose = fk(self.model, q)
        lift_pose[:3, 3] += np.array([0.0, 0.0, max(MIN_RISE, c.lift * clear - risen)])
        above = _insertion_pose(self.cfg, cell_xyz, stem_length, alpha, c.approach * clear, turn)
        ins = _insertion_pose(self.cfg, cell_xyz, stem_length, alpha, 0.0, turn)
        q_l = self.motion.q(lift_pose, q)
        q_a = self.motion.q(above, q_l)
        return np.array([q, q_l, q_a, self.motion.q(ins, q_a)])

    def rank(self, q: np.ndarray, cell: int, stem_length: float, alpha: float, bend: bool = False,
             risen: float = 0.0) -> list[tuple[float, float, np.ndarray | None]]:
        """The first few (turn, clearance, bend) candidates for the transfer from q into the cell at inclination
        alpha, fastest first, whose path (timed roughly) stays clear of the cell; with `bend`, the first's path
        bent as gets there soonest (topp.bend, about a tenth of a second: while the arm goes for the cutting)."""
        cell_xyz, timed = self._cells[cell], []
        for turn in TURNS:
            if not self.motion.clear([_insertion_pose(self.cfg, cell_xyz, stem_length, alpha, 0.0, float(turn))], q):
                continue  # the insertion pose itself touches or is out of reach: no via point helps
            for clear in CLEARANCES:
                try:
                    rough = topp.rough(self.model, self.waypoints(q, cell, stem_length, alpha,
                                                                  float(turn), clear, risen))
                except PlanningError:  # out of reach or limits, or a path that stalls
                    continue
                timed.append((rough.duration, float(turn), clear, rough))
        out = []
        for _, turn, clear, rough in sorted(timed, key=lambda r: r[0]):
            try:
                self.motion.geometry.check(rough)
            except Collision:
                continue
            out.append((turn, clear, None))
            if len(out) == RANKED:
                break
        if bend and out:
            turn, clear, _ = out[0]
            out[0] = (turn, clear, self.motion.bend(self.waypoints(q, cell, stem_length, alpha, turn, clear, risen)))
        return out

    def plan(self, q: np.ndarray, cell: int, stem_length: float, ranked: Ranked | None = None, risen: float = 0.0
             ) -> tuple[JointTrajectory, float, float, float] | None:
        """The fastest clear transfer found from q into tray cell `cell`: (trajectory, compute s, inclination,
        turn), or None. The cell's inclination first, less steep where that touches; at each, the turns as
        ranked (for the first, while the arm went for the cutting, from where the jaws were to close); where
        none of them is clear, the unturned one through ever higher via points with every planner."""
        for alpha in self.alphas_from(self.alpha[cell]):
            same = (ranked is not None and ranked[0][:2] == (cell, alpha)
                    and abs(ranked[0][2] - stem_length) <= RANKED_LENGTH)
            turns = ranked[1] if same else self.rank(q, cell, stem_length, alpha, risen=risen)
            tries = [(t, c, False, b) for t, c, b in turns]
            if self.motion.clear([_insertion_pose(self.cfg, self._cells[cell], stem_length, alpha, 0.0)], q):
                last = CLEARANCES[-1]
                tries += [(0.0, c, c == last, None) for c in CLEARANCES
                          if not any((t, k) == (0.0, c) for t, k, _ in turns) or c == last]
            for turn, clear, fallback, bend in tries:
                try:
                    w = self.waypoints(q, cell, stem_length, alpha, turn, clear, risen)
                    traj, ps = self.motion.plan(w, fallback=fallback, bend=bend)
                    return traj, ps, alpha, turn
                except PlanningError as e:  # a Collision, IK out of reach or limits, or no planner reaching it
                    log.info("transfer to cell %d at %.0f°, turned %.0f°: %s", cell, math.degrees(alpha),
                             math.degrees(turn), e)
        return None


def _insertion_pose(cfg: CellConfig, cell_xyz: np.ndarray, stem_length: float, alpha: float,
                    lift: float, turn: float = 0.0) -> np.ndarray:
    """The config's insertion pose at inclination alpha with this cutting's own petiole → cut-end length."""
    c = replace(cfg, insertion=replace(cfg.insertion, grip_to_stem_end=stem_length))
    return layout.insertion_pose(c, cell_xyz, alpha, lift=lift, turn=turn)
