"""One entry for every planning method: waypoints in, a JointTrajectory and its figures out."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from app.errors import Collision, NoPath, PlanningError
from app.kinematics.fk import tool_velocity_batch
from app.kinematics.model import ArmModel
from app.names import Named
from app.planning import poly353, pso, ruckig_backend, topp
from app.planning.poly353 import Limits
from app.planning.trajectory import JointTrajectory

METHODS = ("pso", "pso-printed", "pso-basic", "optimum", "ruckig", "topp", "conventional")


class CellPlanner(Named):
    """What motion.planner may name; the others stand by where its path would touch."""

    TOPP = "topp"
    RUCKIG = "ruckig"
    PSO = "pso"


CELL_PLANNERS = tuple(CellPlanner)
log = logging.getLogger("planning")
_SCHEDULE = {"pso": "improved", "pso-printed": "printed", "pso-basic": "basic"}


@dataclass(frozen=True)
class Plan:
    method: str
    trajectory: JointTrajectory
    compute_s: float
    history: np.ndarray | None  # swarm: global best after each iteration

    @property
    def duration(self) -> float:
        return self.trajectory.duration


@dataclass(frozen=True)
class Check:
    """A trajectory sampled at `rate`: peaks as ratios to the limits (≤ 1 is within them)."""

    max_vel_ratio: float
    max_acc_ratio: float
    max_tcp_speed: float
    max_tcp_ratio: float
    via_error_rad: float
    end_speed: float


def conventional_times(model: ArmModel, w: np.ndarray, limits: Limits) -> np.ndarray:
    """The conventional 3-5-3 the paper compares with: equal segment times, each long enough for the joint
    with the largest move in any segment to cover it at half its maximum speed; made longer if still
    infeasible, never shorter."""
    moves = np.abs(np.diff(w, axis=0)) / limits.velocity  # (3, 6) seconds at full speed
    t = np.full((1, 3), 2.0 * float(moves.max()))
    lam = max(1.0, float(poly353.feasible_scale(model, w, t, limits)[0]))
    return t[0] * lam


def plan(model: ArmModel, waypoints: np.ndarray, method: str = "pso", limits: Limits | None = None,
         settings: pso.SwarmSettings | None = None, bend: np.ndarray | None = None) -> Plan:
    """bend: the time-optimal path's between its via points (topp.bend); the other methods have fixed paths."""
    limits = Limits.of(model) if limits is None else limits
    w = poly353.validate(model, waypoints, limits)
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    t0 = time.perf_counter()
    history = None
    if np.ptp(w, axis=0).max() < 1e-12:  # nothing to move: the arm stays, for no time
        coeffs = np.zeros((6, 4))
        coeffs[:, 0] = w[0]
        still = JointTrajectory((poly353.PolySegment(coeffs, 0.0),))
        return Plan(method, still, time.perf_counter() - t0, None)
    if method in _SCHEDULE:
        res = pso.swarm(model, w, _SCHEDULE[method], settings or pso.SwarmSettings(), limits)
        traj, history = poly353.trajectory(w, res.times), res.history
    elif method == "optimum":
        times, _ = pso.optimum(model, w, limits)
        traj = poly353.trajectory(w, times)
    elif method == "conventional":
        _, traj = poly353.stretch_for_tcp(model, w, conventional_times(model, w, limits), limits)
    elif method == "topp":
        traj = topp.plan(model, w, limits, bend=bend)
    else:
        traj = ruckig_backend.plan(model, w, limits)
    _check_range(model, traj)
    return Plan(method, traj, time.perf_counter() - t0, history)


class OutOfRange(NoPath):
    """Between its points the trajectory would take a joint past its range."""


def _check_range(model: ArmModel, traj: JointTrajectory, rate: float = 1000.0) -> None:
    # Polynomials through points inside the ranges can still overshoot between them; the control loop
    # would refuse such a setpoint mid-motion, so the plan is refused here instead.
    _, q, _, _ = traj.grid(rate)
    lo, hi = q.min(axis=0), q.max(axis=0)
    bad = np.flatnonzero((lo < model.lower - 1e-9) | (hi > model.upper + 1e-9))
    if bad.size:
        j = int(bad[0])
        worst = lo[j] if lo[j] < model.lower[j] else hi[j]
        raise OutOfRange(f"the trajectory takes J{j + 1} to {np.degrees(worst):.2f}°, outside "
                         f"[{np.degrees(model.lower[j]):.0f}°, {np.degrees(model.upper[j]):.0f}°]")


def check(model: ArmModel, traj: JointTrajectory, waypoints: np.ndarray, limits: Limits | None = None,
          rate: float = 1000.0) -> Check:
    limits = Limits.of(model) if limits is None else limits
    _, q, qd, qdd = traj.grid(rate)
    tcp = float(np.linalg.norm(tool_velocity_batch(model, q, qd), axis=1).max())
    vias = traj.starts[1:3]
    via_q = traj.sample_many(vias)[0]
    ends = traj.sample_many(np.array([0.0, traj.duration]))
    return Check(
        max_vel_ratio=float(np.max(np.abs(qd) / limits.velocity)),
        max_acc_ratio=float(np.max(np.abs(qdd) / limits.acceleration)),
        max_tcp_speed=tcp,
        max_tcp_ratio=tcp / limits.tcp_speed,
        via_error_rad=float(max(np.abs(via_q - waypoints[1:3]).max(), np.abs(ends[0] - waypoints[[0, 3]]).max())),
        end_speed=float(np.abs(ends[1]).max()),
    )


def plan_clear(model: ArmModel, waypoints: np.ndarray, methods: list[str],
               check: Callable[[JointTrajectory], None], bend: np.ndarray | None = None
               ) -> tuple[JointTrajectory, float]:
    """The first of `methods` whose trajectory through the waypoints passes `check` (which raises Collision):
    (trajectory, compute s of every try); the last PlanningError where none does. With a bend, the time-optimal
    path bent so first, then as the methods come."""
    total, err = 0.0, None
    if bend is not None and CellPlanner.TOPP in methods:
        try:  # a bent path that fails names no refusal: the unbent paths' failure does
            p = plan(model, waypoints, CellPlanner.TOPP, bend=bend)
            total += p.compute_s
            check(p.trajectory)
            return p.trajectory, total
        except PlanningError as e:
            log.info("topp bent: %s", e)
    for m in methods:
        try:
            p = plan(model, waypoints, m)
        except PlanningError as e:
            # The 3-5-3 overshoots a joint's range here (ruckig keeps positions inside by construction),
            # or a path stalls for the path timing: the next method may still get there.
            log.info("%s: %s", m, e)
            err = err or e
            continue
        total += p.compute_s
        try:
            check(p.trajectory)
            return p.trajectory, total
        except Collision as e:
            log.info("%s: %s", m, e)
            err = e
    raise err or NoPath("no planner reached the waypoints")


def rest_to_rest_time(a: np.ndarray, b: np.ndarray, vmax: np.ndarray, amax: np.ndarray) -> float:
    """Time-optimal rest-to-rest time between joint vectors under velocity and acceleration limits: per
    joint a trapezoid (or a triangle when the move is short), the slowest joint sets it. A true lower bound
    for any trajectory between the two."""
    d = np.abs(np.asarray(b) - np.asarray(a))
    tri = d < vmax**2 / amax
    t = np.where(tri, 2 * np.sqrt(d / amax), d / vmax + vmax / amax)
    return float(t.max())
