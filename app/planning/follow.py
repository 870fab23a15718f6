"""Conveyor tracking: a rest-to-rest trajectory made to ride the belt over a window of its time.

The cell's planners are rest-to-rest. A grasp on the move is one of those in the belt's frame: the approach
comes to rest over the cutting, the jaws close, the arm lifts off. Seen from the base, the tool adds the belt's
travel wherever the window's weight w(t) is 1, and none before it starts or after it ends; in between, w rises
and falls smoothly (smoothstep), so the tool's velocity goes from the arm's own to the belt's and back with no
jump:

    p(t) = p_base(t) + v · ∫₀ᵗ w(s) g(t₀ + s) ds

v: the belt's velocity at full speed (base x, y); g: its gain on the belt's timeline (its ramps and stops,
app.perception.belt); t₀: where the trajectory's t = 0 falls on that timeline. While the base trajectory stands
still and w = 1, the tool moves exactly as the belt does. The joints come from the IK of p(t) on a fine grid
(from the joints of the sample before: one branch throughout), played between the grid's samples as cubic
Hermite curves; outside the window the base trajectory plays as it was planned.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from app.kinematics import ik
from app.kinematics.fk import fk, fk_batch
from app.kinematics.model import ArmModel
from app.perception.belt import BeltTimeline
from app.planning.trajectory import JointTrajectory

GRID_S = 0.004  # s between the IK samples by default: the control period, at which the loop streams them
FINE_S = 0.0005  # s between the samples the belt's travel is integrated over


@dataclass(frozen=True)
class Ride:
    """What the tool rides: the belt's velocity at full speed (m/s, base x and y), its timeline, and t0 (s on
    that timeline) where the trajectory's t = 0 falls."""

    velocity: np.ndarray
    belt: BeltTimeline
    t0: float
    # m (base x, y) the tool is moved by as it takes up the belt's speed, and kept moved: where the cutting is
    # predicted at the approach's own end, less where that approach was planned to (a plan's intercept iterations
    # stop a few milliseconds short of agreeing)
    shift: np.ndarray = field(default_factory=lambda: np.zeros(2))

    def offset(self, t: np.ndarray, window: tuple[float, float, float, float]) -> np.ndarray:
        """(N, 2): the tool's offset from the base trajectory at trajectory times t (ascending, from window[0])."""
        t = np.asarray(t, float)
        fine = np.linspace(t[0], t[-1], max(2, int(np.ceil((t[-1] - t[0]) / FINE_S)) + 1))
        rate = weight(fine, window) * np.array([self.belt.gain(self.t0 + float(x)) for x in fine])
        travel = np.concatenate([[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) * np.diff(fine))])
        rise = _rise(t, window[0], window[1])
        return (np.interp(t, fine, travel)[:, None] * np.asarray(self.velocity, float)[None, :2]
                + rise[:, None] * np.asarray(self.shift, float)[None, :2])


def _rise(t: np.ndarray, a: float, b: float) -> np.ndarray:
    """0 before a, 1 from b on, smoothstep between."""
    x = np.clip((np.asarray(t, float) - a) / max(b - a, 1e-9), 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def weight(t: np.ndarray, window: tuple[float, float, float, float]) -> np.ndarray:
    """0 before window[0], rising to 1 at window[1], 1 until window[2], falling to 0 at window[3] (smoothstep)."""
    a, b, c, d = window
    return np.minimum(_rise(t, a, b), 1.0 - _rise(t, c, d))


@dataclass(frozen=True)
class _Ridden:
    """The base trajectory before the window, the ridden samples from its start to the end."""

    base: JointTrajectory
    start: float
    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    duration: float

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = np.asarray(t, float)
        q, qd, qdd = self.base.sample_many(np.minimum(t, self.start))
        late = t >= self.start
        if late.any():
            q[late], qd[late], qdd[late] = _hermite(self.t, self.q, self.qd, t[late])
        return q, qd, qdd


def _hermite(ts: np.ndarray, q: np.ndarray, qd: np.ndarray, t: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    i = np.clip(np.searchsorted(ts, t, side="right") - 1, 0, len(ts) - 2)
    h = (ts[i + 1] - ts[i])[:, None]
    s = np.clip((t - ts[i])[:, None] / h, 0.0, 1.0)
    p0, p1, m0, m1 = q[i], q[i + 1], qd[i] * h, qd[i + 1] * h
    s2, s3 = s * s, s * s * s
    pos = (2 * s3 - 3 * s2 + 1) * p0 + (s3 - 2 * s2 + s) * m0 + (-2 * s3 + 3 * s2) * p1 + (s3 - s2) * m1
    vel = ((6 * s2 - 6 * s) * p0 + (3 * s2 - 4 * s + 1) * m0 + (-6 * s2 + 6 * s) * p1 + (3 * s2 - 2 * s) * m1) / h
    acc = ((12 * s - 6) * p0 + (6 * s - 4) * m0 + (-12 * s + 6) * p1 + (6 * s - 2) * m1) / (h * h)
    return pos, vel, acc


def ride(model: ArmModel, base: JointTrajectory, rider: Ride, window: tuple[float, float, float, float],
         grid: float = GRID_S) -> JointTrajectory:
    """`base` with the tool riding the belt over `window` (trajectory times: rise from, at full, fall from, gone
    by), its IK every `grid` s from t = 0 (the control period: the streamed samples are exact): Unreachable or
    OutOfLimits (app.kinematics.ik) where the ridden poses leave the arm's reach."""
    a = grid * np.floor(max(0.0, window[0]) / grid)
    t = np.arange(a, base.duration, grid)
    t = np.append(t, base.duration) if base.duration - t[-1] > 1e-9 else t
    q_base = base.sample_many(t)[0]
    off = rider.offset(t, window)
    q = np.empty_like(q_base)
    near = q_base[0]
    for k in range(len(t)):
        pose = fk(model, q_base[k])
        pose[:2, 3] += off[k]
        q[k] = near = ik.ik(model, pose, current=near)
    qd = np.gradient(q, t, axis=0)
    qd[0] = base.sample(a)[1]  # the ridden part starts from the base's own state
    if window[3] <= base.duration:
        qd[-1] = 0.0  # at rest again at the end, the offset no longer growing
    return JointTrajectory((_Ridden(base, a, t, q, qd, base.duration),))


def offset_at(rider: Ride, window: tuple[float, float, float, float], at: float) -> np.ndarray:
    """(2,): the offset at trajectory time `at`."""
    if at <= window[0]:
        return _rise(np.array([at]), window[0], window[1])[0] * np.asarray(rider.shift, float)[:2]
    return rider.offset(np.array([window[0], at]), window)[-1]


def over_limits(model: ArmModel, traj: JointTrajectory, period: float, share: float = 0.98) -> str | None:
    """What of traj, streamed at `period`, goes past `share` of a joint's velocity or acceleration limit (the
    real-time core refuses a setpoint past either) or past the TCP's speed limit, or None."""
    t = np.append(np.arange(0.0, traj.duration, period), traj.duration + np.arange(1, 3) * period)
    q = traj.sample_many(t)[0]
    step = np.abs(np.diff(q, axis=0)).max(axis=0) / (model.max_velocity * period)
    change = np.abs(np.diff(q, 2, axis=0)).max(axis=0) / (model.max_acceleration * period * period)
    for name, ratio in (("velocity", step), ("acceleration", change)):
        j = int(np.argmax(ratio))
        if ratio[j] > share:
            return f"joint {j + 1} at {ratio[j]:.0%} of its {name} limit"
    tcp = np.linalg.norm(np.diff(fk_batch(model, q)[:, :3, 3], axis=0), axis=1).max() / period
    if tcp > model.max_tcp_speed * (1 + 1e-6):
        return f"the tool at {tcp:.3f} m/s, past its limit of {model.max_tcp_speed} m/s"
    return None
