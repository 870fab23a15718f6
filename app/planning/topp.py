"""Time-optimal motion along a joint path under joint velocity, joint acceleration and TCP speed limits.

The joint-space planners (3-5-3, ruckig) meet the TCP speed limit only by slowing the whole motion, yet
that limit binds only where the tool is fast: they give time away everywhere else. Here the path is fixed
first, a C² cubic spline in joint space through the four points, and then only its timing s(t) is chosen:
the time-optimal path parameterisation by reachability analysis (TOPP-RA, Pham & Pham 2018) on a grid of
the path parameter. With x = ṡ² and u = s̈, every limit is linear in (x, u) at a grid point:

    joint velocity   q'ⱼ² x ≤ vⱼ²              TCP speed   |J q'|² x ≤ v_tcp²
    joint accel.     −aⱼ ≤ q'ⱼ u + q''ⱼ x ≤ aⱼ  and between grid points x₊ = x + 2 Δs u.

A backward pass finds, per grid point, the largest x from which the end can still be reached at rest; a
forward pass then takes the largest u that stays below them. For a fixed x, each acceleration term allows u
in [−γ + β x, γ + β x], so every condition is a set of linear inequalities in x alone, solved in closed
form. The acceleration is held at both ends of every interval; inside them it can exceed its limit by
about a percent, so the profile is computed for slightly lower limits and the result is checked at 1 kHz.

The acceleration is piecewise constant in time (the optimum switches between limits): unlike ruckig's,
this motion is not jerk-limited.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

from app.errors import NoPath
from app.kinematics.fk import tool_velocity_batch
from app.kinematics.model import ArmModel
from app.planning import poly353
from app.planning.poly353 import Limits
from app.planning.trajectory import JointTrajectory

STEP = 0.01  # grid spacing of the path parameter (rad of joint-space chord)
MARGIN = 0.995  # the profile's share of the acceleration limit, for the error between grid points
# Between chordal (1) and centripetal (0.5) knots: centripetal ones hug the via points closest but bend sharply
# there (slower, and off the retract's axis by up to 10 mm within 20 mm of the ends); at 0.75 the path stays within
# 3 mm of the axis there and the legs of a tray are 8 % shorter than chordal.
KNOT_EXPONENT = 0.75
# The bend's search (`bend`): rough timings it may take (60: 4 % off a leg on average, 200: 4.4 %) and the first
# step of each joint's offset (rad).
BEND_EVALS = 60
BEND_SIMPLEX = 0.15


@dataclass(frozen=True)
class Path:
    """A joint path q(s): a cubic spline through the waypoints, s about the joint-space chord length (rad).
    `ends`: the knots where the waypoints lie (a bend adds one between the two via points that is none)."""

    spline: CubicSpline
    ends: tuple[int, ...] = ()

    @classmethod
    def through(cls, waypoints: np.ndarray, bend: np.ndarray | None = None) -> Path:
        """bend (6,): the path between the two via points drawn through their midpoint moved by it (rad)."""
        waypoints = np.asarray(waypoints, dtype=float)
        ends = tuple(range(len(waypoints)))
        if bend is not None and len(waypoints) == 4:
            mid = 0.5 * (waypoints[1] + waypoints[2]) + np.asarray(bend, dtype=float)
            waypoints = np.vstack([waypoints[:2], mid, waypoints[2:]])
            ends = (0, 1, 3, 4)
        steps = np.linalg.norm(np.diff(waypoints, axis=0), axis=1)
        same = np.flatnonzero(steps <= 1e-9 * max(float(steps.sum()), 1e-300))
        if same.size:
            names = ["start"] + [f"via {k}" for k in range(1, len(ends) - 1)] + ["goal"]
            if len(ends) < len(waypoints):
                names.insert(2, "the bend")
            i = int(same[0])
            raise NoPath(f"{names[i + 1]} is the same as {names[i]}: the path has no direction there")
        # Knots spaced by chord^KNOT_EXPONENT, not by chord: between a short rise and a long traverse the
        # chordal spline overshoots, far above its via points (113 mm on average over 35 mm ones), and the
        # detour costs time; scaled back to the chord's total so s keeps its units for the grid.
        knots = np.concatenate([[0.0], np.cumsum(steps**KNOT_EXPONENT)])
        knots *= float(steps.sum()) / float(knots[-1])
        return cls(CubicSpline(knots, waypoints, bc_type="natural", axis=0), ends)

    @property
    def length(self) -> float:
        return float(self.spline.x[-1])

    def sample(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """q, q', q'' (M, 6) at path parameters s (M,)."""
        s = np.clip(np.asarray(s, dtype=float), 0.0, self.length)
        return self.spline(s), self.spline(s, 1), self.spline(s, 2)


@dataclass(frozen=True)
class Profile:
    """The timing on the grid: path parameter s, path speed ṡ and time t at each grid point, and the path
    acceleration u on each interval."""

    s: np.ndarray
    sd: np.ndarray
    u: np.ndarray
    t: np.ndarray


def _upper(coef: list[float], rhs: list[float], hi: float) -> float:
    """The largest x ≤ hi with every coef·x ≤ rhs (−inf where none; x ≥ 0 is checked by the caller)."""
    for c, r in zip(coef, rhs, strict=True):
        if c > 1e-12:
            hi = min(hi, r / c)
        elif c < -1e-12:
            if r / c > hi:
                return -math.inf
        elif r < 0:
            return -math.inf
    return hi


def profile(s: np.ndarray, dq: np.ndarray, ddq: np.ndarray, tcp_gain: np.ndarray, limits: Limits) -> Profile:
    """The time-optimal rest-to-rest timing along a path sampled at s (N,): dq = q'(s), ddq = q''(s)
    (N, 6), tcp_gain = |J(q) q'(s)| (N,). ValueError where the path cannot be followed within the limits."""
    n = s.size
    ds = np.diff(s)
    a = np.tile(limits.acceleration, 2)
    # On interval i the acceleration is held at both ends: q'ᵢ u + q''ᵢ x at its start, and at its end, with
    # x₊ = x + 2Δu, (q'₊ + 2Δ q''₊) u + q''₊ x; else it runs over where the path turns sharply (|q'| small).
    lead = np.concatenate([dq[:-1], dq[1:] + 2.0 * ds[:, None] * ddq[1:]], axis=1)  # (N−1, 12)
    curv = np.concatenate([ddq[:-1], ddq[1:]], axis=1)
    moving = np.abs(lead) >= 1e-9
    safe = np.where(moving, lead, 1.0)
    gamma = np.where(moving, a / np.abs(safe), np.inf)
    beta = np.where(moving, -curv / safe, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        xmax = np.minimum(np.min((limits.velocity / np.abs(dq)) ** 2, axis=1), (limits.tcp_speed / tcp_gain) ** 2)
        # Where a term has no u in it, its acceleration is the curvature's alone: |q''| x ≤ a.
        cap = np.where(moving, np.inf, a / np.abs(curv)).min(axis=1)
        # Every term's u interval overlaps every other's: (βⱼ − βₖ) x ≤ γⱼ + γₖ.
        both = moving[:, :, None] & moving[:, None, :]
        pc = np.where(both, beta[:, :, None] - beta[:, None, :], 0.0).reshape(n - 1, -1)
        pr = np.where(both, gamma[:, :, None] + gamma[:, None, :], 1.0).reshape(n - 1, -1)
        cap = np.minimum(cap, np.where(pc > 1e-12, pr / pc, np.inf).min(axis=1))
    xmax[:-1] = np.minimum(xmax[:-1], cap)
    cols = [np.flatnonzero(m).tolist() for m in moving]
    g, b, d = gamma.tolist(), beta.tolist(), ds.tolist()

    # Backward: the largest x at each point from which the end is reached at rest (x = u = 0 is always
    # within these limits, so the smallest is 0). Some u in every term's interval [−γ + βx, γ + βx] keeps
    # 0 ≤ x + 2Δu ≤ hi₊:  (2Δβ + 1) x ≤ hi₊ + 2Δγ  and  −(2Δβ + 1) x ≤ 2Δγ.
    hi = [0.0] * n
    for i in range(n - 2, -1, -1):
        d2 = 2.0 * d[i]
        coef = [d2 * b[i][j] + 1.0 for j in cols[i]]
        rhs = [hi[i + 1] + d2 * g[i][j] for j in cols[i]] + [d2 * g[i][j] for j in cols[i]]
        hi[i] = _upper(coef + [-c for c in coef], rhs, float(xmax[i]))
        if hi[i] < 0.0:
            raise NoPath(f"the path cannot be followed within the limits at s = {s[i]:.4f} of {s[-1]:.4f}")

    # Forward: the largest u that stays within the limits and inside the next point's set.
    x, u = [0.0] * n, [0.0] * (n - 1)
    for i in range(n - 1):
        d2 = 2.0 * d[i]
        top = min([(hi[i + 1] - x[i]) / d2] + [g[i][j] + b[i][j] * x[i] for j in cols[i]])
        x[i + 1] = min(max(x[i] + d2 * top, 0.0), hi[i + 1])
        u[i] = (x[i + 1] - x[i]) / d2
    sd = np.sqrt(np.asarray(x))
    pair = sd[:-1] + sd[1:]
    if np.any(pair <= 0.0):
        raise NoPath("the path stalls: the limits allow no speed along part of it")
    t = np.concatenate([[0.0], np.cumsum(2.0 * ds / pair)])
    return Profile(s, sd, np.array(u), t)


@dataclass(frozen=True)
class RetimedSegment:
    """A path played with a timing profile."""

    path: Path
    prof: Profile
    duration: float

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        p = self.prof
        t = np.clip(np.asarray(t, dtype=float), 0.0, self.duration)
        i = np.clip(np.searchsorted(p.t, t, side="right") - 1, 0, p.u.size - 1)
        tau = t - p.t[i]
        s = p.s[i] + p.sd[i] * tau + 0.5 * p.u[i] * tau**2
        sd = np.maximum(p.sd[i] + p.u[i] * tau, 0.0)
        q, dq, ddq = self.path.sample(s)
        return q, dq * sd[:, None], dq * p.u[i][:, None] + ddq * (sd**2)[:, None]


def retime(model: ArmModel, path: Path, limits: Limits, step: float = STEP) -> JointTrajectory:
    """The path, time-optimal under the limits on a grid of about `step`, at rest at both ends: one segment
    per pair of waypoints, so the trajectory's segment starts are the times it passes them."""
    knots = path.spline.x
    pieces = [np.linspace(a, b, max(int(np.ceil((b - a) / step)), 2) + 1)
              for a, b in zip(knots[:-1], knots[1:], strict=True)]
    s = np.concatenate([pieces[0]] + [p[1:] for p in pieces[1:]])
    q, dq, ddq = path.sample(s)
    gain = np.linalg.norm(tool_velocity_batch(model, q, dq), axis=1)
    prof = profile(s, dq, ddq, gain, limits)
    at = np.cumsum([0] + [p.size - 1 for p in pieces])
    ends = at[list(path.ends)] if path.ends else at
    segs = []
    for i0, i1 in zip(ends[:-1], ends[1:], strict=True):
        part = Profile(prof.s[i0:i1 + 1], prof.sd[i0:i1 + 1], prof.u[i0:i1], prof.t[i0:i1 + 1] - prof.t[i0])
        segs.append(RetimedSegment(path, part, float(part.t[-1])))
    return JointTrajectory(tuple(segs))


def rough(model: ArmModel, waypoints: np.ndarray, limits: Limits | None = None, step: float = 0.05,
          bend: np.ndarray | None = None) -> JointTrajectory:
    """The motion `plan` gives through the waypoints, on a coarser grid: its path is the same, its duration
    within about 0.1 % of it, at a ninth of the cost; for ranking candidate paths, not for streaming.
    ValueError where the path stalls."""
    limits = Limits.of(model) if limits is None else limits
    inner = Limits(limits.velocity, limits.acceleration * MARGIN, limits.tcp_speed)
    return retime(model, Path.through(np.asarray(waypoints, dtype=float), bend), inner, step)


def bend(model: ArmModel, waypoints: np.ndarray, limits: Limits | None = None, evals: int = BEND_EVALS
         ) -> np.ndarray | None:
    """The bend (Path.through) of the path between the two via points that gets through the four waypoints
    soonest, by Nelder–Mead on the rough timing from the unbent path; None where no bend found is faster.

    The via points fix where the jaws leave and arrive along their axes; between them the spline through the
    four points is only one of many paths, and rarely the fastest: the joints' limits and the TCP's bind in
    different places along it. One knot more, placed by its timing, takes 4 % off a leg on average."""
    from scipy.optimize import minimize

    w = np.asarray(waypoints, dtype=float)

    def duration(d: np.ndarray) -> float:
        try:
            return rough(model, w, limits, bend=d).duration
        except (NoPath, ValueError):
            return math.inf

    plain = duration(np.zeros(6))
    if not math.isfinite(plain):
        return None
    best = minimize(duration, np.zeros(6), method="Nelder-Mead",
                    options={"maxfev": evals, "initial_simplex": np.vstack([np.zeros(6), BEND_SIMPLEX * np.eye(6)])})
    return np.asarray(best.x) if best.fun < plain - 1e-3 else None


def plan(model: ArmModel, waypoints: np.ndarray, limits: Limits | None = None,
         rate: float = 1000.0, bend: np.ndarray | None = None) -> JointTrajectory:
    """The fastest motion along the spline through the 4 waypoints (bent between the via points by `bend`),
    at rest at both ends, within every limit at `rate` Hz."""
    limits = Limits.of(model) if limits is None else limits
    w = poly353.validate(model, waypoints, limits)
    path = Path.through(w, bend)
    share = np.array([1.0, MARGIN, 1.0])  # of the velocity, acceleration and TCP speed limits
    for _ in range(5):
        inner = Limits(limits.velocity * share[0], limits.acceleration * share[1], limits.tcp_speed * share[2])
        traj = retime(model, path, inner)
        _, q, qd, qdd = traj.grid(rate)
        over = np.array([np.max(np.abs(qd) / limits.velocity), np.max(np.abs(qdd) / limits.acceleration),
                         np.linalg.norm(tool_velocity_batch(model, q, qd), axis=1).max() / limits.tcp_speed])
        if np.all(over <= 1.0 + 1e-9):
            return traj
        share = np.where(over > 1.0, share * 0.9995 / over, share)
    raise NoPath("topp: could not keep the limits between grid points")
