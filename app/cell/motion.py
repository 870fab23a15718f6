"""What the cycle plans with: the arm model, the cell's geometry and the configured planner. IK near a
posture, whether poses are reachable and clear, and plans that stay clear (the other planners where the
configured one's path would touch)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from app.kinematics import ik
from app.kinematics.model import ArmModel
from app.planning import planner, topp
from app.planning.collision import CellGeometry
from app.planning.planner import CellPlanner
from app.planning.trajectory import JointTrajectory


def _nothing() -> None:
    pass


class Motion:
    def __init__(self, model: ArmModel, geometry: CellGeometry, method: CellPlanner) -> None:
        self.model, self.geometry, self.method = model, geometry, method
        # Called as each plan starts: the cell's call-in to the stream's host watchdog (a cell planning a choice
        # among several cuttings on a loaded machine is computing, not stuck; one plan is the longest it is silent).
        self.alive: Callable[[], None] = _nothing

    def plan(self, waypoints: np.ndarray, fallback: bool = True, bend: np.ndarray | None = None
             ) -> tuple[JointTrajectory, float]:
        """A trajectory through the waypoints that is clear of the cell (Collision where none is found); with
        `fallback`, the other planners where the configured one's path would touch. bend: the time-optimal
        path's between the via points (topp.bend), tried first where the configured planner is that one."""
        self.alive()
        methods = [self.method] + [m for m in planner.CELL_PLANNERS if m != self.method and fallback]
        bend = bend if self.method == CellPlanner.TOPP else None
        return planner.plan_clear(self.model, waypoints, methods, self.geometry.check, bend)

    def bend(self, waypoints: np.ndarray) -> np.ndarray | None:
        """The bend that gets the time-optimal planner through the waypoints soonest (None: none faster, or
        another planner is configured)."""
        self.alive()
        return topp.bend(self.model, waypoints) if self.method == CellPlanner.TOPP else None

    def plan_to(self, a: np.ndarray, b: np.ndarray) -> JointTrajectory:
        w = np.array([a, a + (b - a) / 3, a + 2 * (b - a) / 3, b])
        return self.plan(w)[0]

    def q(self, pose: np.ndarray, near: np.ndarray) -> np.ndarray:
        return ik.ik(self.model, pose, current=near)

    def clear(self, poses: list[np.ndarray], near: np.ndarray) -> bool:
        """Each pose reachable (IK from the one before, the first from `near`) and clear of the cell."""
        q = near
        try:
            for pose in poses:
                q = self.q(pose, q)
                if self.geometry.contact(q) is not None:
                    return False
        except (ik.Unreachable, ik.OutOfLimits):
            return False
        return True
