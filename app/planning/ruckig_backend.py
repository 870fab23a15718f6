"""Time-optimal, jerk-limited motion through the same points with ruckig, chained state to state.

Ruckig's own waypoint feature goes through its cloud API, which a cell without network cannot use, so
each leg is one offline state-to-state calculation: from the state at one point to a chosen state at the
next. The via-point states are the 3-5-3 reference optimum's velocity there with zero acceleration
(ruckig then only has to match a velocity; a non-zero target acceleration rarely saves time and often makes
the leg longer). The TCP speed limit is not one of ruckig's: when the 1 kHz check finds it exceeded, the
joint velocity limits and the via velocities shrink by that ratio and the legs are computed again.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from ruckig import InputParameter, Result, Ruckig, Trajectory

from app.errors import NoPath
from app.kinematics.fk import tool_velocity_batch
from app.kinematics.model import ArmModel
from app.planning import poly353
from app.planning.poly353 import Limits
from app.planning.trajectory import JointTrajectory


@dataclass(frozen=True)
class RuckigSegment:
    traj: Trajectory
    duration: float

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rows = [self.traj.at_time(float(x)) for x in np.atleast_1d(t)]
        q, qd, qdd = (np.array([r[i] for r in rows]).reshape(-1, 6) for i in range(3))
        return q, qd, qdd


def _leg(start: tuple[np.ndarray, np.ndarray], goal: tuple[np.ndarray, np.ndarray], vmax: np.ndarray,
         amax: np.ndarray, jmax: np.ndarray, lower: np.ndarray | None = None,
         upper: np.ndarray | None = None) -> RuckigSegment:
    otg = Ruckig(6)
    inp = InputParameter(6)
    inp.current_position, inp.current_velocity = start[0].tolist(), start[1].tolist()
    inp.current_acceleration = [0.0] * 6
    inp.target_position, inp.target_velocity = goal[0].tolist(), goal[1].tolist()
    inp.target_acceleration = [0.0] * 6
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = vmax.tolist(), amax.tolist(), jmax.tolist()
    if lower is not None:
        inp.min_position, inp.max_position = lower.tolist(), upper.tolist()
    traj = Trajectory(6)
    res = otg.calculate(inp, traj)
    if res not in (Result.Working, Result.Finished):
        raise NoPath(f"ruckig could not plan a leg ({res})")
    return RuckigSegment(traj, float(traj.duration))


def plan(model: ArmModel, waypoints: np.ndarray, limits: Limits | None = None,
         via_velocities: np.ndarray | None = None, rate: float = 1000.0) -> JointTrajectory:
    """A jerk-limited trajectory through the 4 waypoints, at rest at both ends, within every limit."""
    limits = Limits.of(model) if limits is None else limits
    w = poly353.validate(model, waypoints, limits)
    if via_velocities is None:
        from app.planning.pso import optimum

        times, _ = optimum(model, w, limits)
        traj = poly353.trajectory(w, times)
        via_velocities = np.array([traj.sample(times[0])[1], traj.sample(times[0] + times[1])[1]])
    scale = 1.0
    for _ in range(20):
        vmax = limits.velocity * scale
        vias = np.clip(via_velocities * scale, -vmax, vmax)
        states = [(w[0], np.zeros(6)), (w[1], vias[0]), (w[2], vias[1]), (w[3], np.zeros(6))]
        segs = tuple(_leg(states[i], states[i + 1], vmax, limits.acceleration, model.max_jerk, model.lower, model.upper)
                     for i in range(3))
        out = JointTrajectory(segs)
        _, q, qd, _ = out.grid(rate)
        tcp = float(np.linalg.norm(tool_velocity_batch(model, q, qd), axis=1).max())
        if tcp <= limits.tcp_speed:
            return out
        scale *= limits.tcp_speed / tcp * 0.999
    raise NoPath("ruckig: could not meet the TCP speed limit")
