"""Particle swarms over the 3-5-3 segment times (paper eqs. 11–13), and the reference optimum.

Fitness of a time triple t: its total time after the exact feasible scale, λ(t)·Σt. It is the same for
every multiple of t, so each particle stands for the feasible trajectory of its ratios, and the swarm never
returns an infeasible one.

Schedules of the learning factors (k = 1..N):
- "improved": the usual time-varying form, c1 = 2·sin²(π/2·(1 − k/N)) falling, c2 = 2·sin²(π·k/(2N))
  rising: explore first, then converge on the global best.
- "printed": eq. 12 exactly as the paper prints it, c1 = 2·sin²(π/2·(1 − 1/k)), which grows with k
  like c2.
- "basic": the paper's comparison, c1 = c2 = 0.55, ω = 0.55.
The improved and printed swarms use the inertia of eq. 13, ω = ω_max − k·(ω_max − ω_min)/N.

The swarm evaluates the cheap analytic joint scale of every particle, and the sampled TCP speed only for
particles whose joint-only fitness (a lower bound) could beat their personal best: exact, and much less
work once the swarm has gathered. Where the C kernel of poly353 is built, each iteration (the update,
that fitness, the personal and global bests) is one call of it; the numpy loop in `swarm`, with
`_fitness_py`, is its reference and the fallback.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from app.kinematics.model import ArmModel
from app.planning import poly353
from app.planning.poly353 import Limits

SCHEDULES = ("improved", "printed", "basic")


@dataclass(frozen=True)
class SwarmSettings:
    """The paper's settings (section 3.2)."""

    particles: int = 50
    iterations: int = 200
    bounds: tuple[float, float] = (1e-6, 1.0)
    w_max: float = 0.9
    w_min: float = 0.4
    basic_c: float = 0.55
    basic_w: float = 0.55
    seed: int = 0


@dataclass(frozen=True)
class SwarmResult:
    times: np.ndarray  # best time triple, scaled to the limits
    duration: float
    history: np.ndarray  # global best fitness after each iteration (s)
    evaluations: int  # TCP evaluations of particles


def factors(schedule: str, k: int, n: int, s: SwarmSettings) -> tuple[float, float, float]:
    """(ω, c1, c2) at iteration k of n (k from 1)."""
    if schedule == "basic":
        return s.basic_w, s.basic_c, s.basic_c
    w = s.w_max - k * (s.w_max - s.w_min) / n
    c2 = 2.0 * math.sin(math.pi * k / (2 * n)) ** 2
    if schedule == "improved":
        c1 = 2.0 * math.sin(math.pi / 2 * (1 - k / n)) ** 2
    elif schedule == "printed":
        c1 = 2.0 * math.sin(math.pi / 2 * (1 - 1 / k)) ** 2
    else:
        raise ValueError(f"schedule must be one of {SCHEDULES}, got {schedule!r}")
    return w, c1, c2


def _fitness_py(model: ArmModel, w: np.ndarray, x: np.ndarray, limits: Limits, bound: np.ndarray
                ) -> tuple[np.ndarray, int]:
    """λ·Σt for particles x (P, 3), and how many needed their TCP speed; particles whose joint-only value
    is not below `bound` get that value (a lower bound, enough to know they do not improve). The numpy
    reference of the kernel's fitness, which may stop earlier: where a value is not below the bound, any
    lower bound not below it does."""
    total = x.sum(axis=1)
    lam = poly353._joint_scale_py(w, x, limits)
    fit = lam * total
    need = fit < bound
    if need.any():
        tcp = poly353._tcp_peak_py(model, w, x[need]) / limits.tcp_speed
        fit[need] = np.maximum(lam[need], tcp) * total[need]
    return fit, int(need.sum())


def _fitness_of(model: ArmModel, w: np.ndarray, limits: Limits
                ) -> Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, int]]:
    """`_fitness_py` of one move as f(x, bound) → (fit, n): in the C kernel where it is built, its inputs
    packed once. The kernel's may stop earlier: where a value is not below the bound, it gives a lower
    bound of it that is not below the bound either; values below it, and n, are the reference's."""
    packed = poly353.pack(model, w, limits)
    if packed is None:
        return lambda x, bound: _fitness_py(model, w, x, limits, bound)
    move, chain = packed
    kernel = poly353._plan353c.fitness

    def fitness(x: np.ndarray, bound: np.ndarray) -> tuple[np.ndarray, int]:
        x = np.ascontiguousarray(x, dtype=float)
        out = np.empty(x.shape[0])
        return out, kernel(move, chain, x, np.ascontiguousarray(bound, dtype=float), out)

    return fitness


def _step_of(model: ArmModel, w: np.ndarray, limits: Limits) -> Callable[..., tuple[int, int]] | None:
    """One iteration of `swarm`'s loop in the C kernel for one move, in place:
    step(x, v, pbest, pfit, r, omega, c1, c2, vmax, lo, hi, g) → (g, n). None where it is not built."""
    packed = poly353.pack(model, w, limits)
    if packed is None:
        return None
    move, chain = packed
    kernel = poly353._plan353c.step
    return lambda *state: kernel(move, chain, *state)


def swarm(model: ArmModel, waypoints: np.ndarray, schedule: str = "improved",
          settings: SwarmSettings = SwarmSettings(), limits: Limits | None = None) -> SwarmResult:
    """Minimise the 3-5-3 duration over the segment times with a particle swarm; seeded, deterministic."""
    limits = Limits.of(model) if limits is None else limits
    w = poly353.validate(model, waypoints, limits)
    if schedule not in SCHEDULES:
        raise ValueError(f"schedule must be one of {SCHEDULES}, got {schedule!r}")
    s = settings
    rng = np.random.default_rng(s.seed)
    lo, hi = s.bounds
    vmax = 0.2 * (hi - lo)
    x = rng.uniform(lo, hi, (s.particles, 3))
    v = rng.uniform(-vmax, vmax, (s.particles, 3))
    pbest = x.copy()
    fitness, step = _fitness_of(model, w, limits), _step_of(model, w, limits)
    pfit, evals = fitness(x, np.full(s.particles, np.inf))
    g = int(np.argmin(pfit))
    history = np.empty(s.iterations)
    for k in range(1, s.iterations + 1):
        omega, c1, c2 = factors(schedule, k, s.iterations, s)
        r = rng.random((2, s.particles, 3))
        if step is not None:  # the same, in C (in place)
            g, n = step(x, v, pbest, pfit, r, omega, c1, c2, vmax, lo, hi, g)
        else:
            r1, r2 = r
            v = omega * v + c1 * r1 * (pbest - x) + c2 * r2 * (pbest[g] - x)
            np.clip(v, -vmax, vmax, out=v)
            x = np.clip(x + v, lo, hi)
            fit, n = fitness(x, pfit)
            better = fit < pfit
            pbest[better], pfit[better] = x[better], fit[better]
            g = int(np.argmin(pfit))
        evals += n
        history[k - 1] = pfit[g]
    times, traj = poly353.make_feasible(model, w, pbest[g], limits)
    return SwarmResult(times=times, duration=traj.duration, history=history, evaluations=evals)


def optimum(model: ArmModel, waypoints: np.ndarray, limits: Limits | None = None, grid: int = 120
            ) -> tuple[np.ndarray, float]:
    """The reference optimum of the 3-5-3 family, independent of any swarm: a dense grid over the two
    time ratios (t1 + t2 + t3 = 1), then Nelder–Mead from the best grid point. Returns the time triple
    scaled to the limits (1 kHz TCP check) and its duration."""
    limits = Limits.of(model) if limits is None else limits
    w = poly353.validate(model, waypoints, limits)
    r = (np.arange(grid) + 0.5) / grid
    r1, r2 = np.meshgrid(r, r, indexing="ij")
    keep = r1 + r2 < 1.0 - 0.5 / grid
    x = np.stack([r1[keep], r2[keep], 1.0 - r1[keep] - r2[keep]], axis=1)
    fit = np.concatenate([poly353.feasible_scale(model, w, chunk, limits) for chunk in np.array_split(x, 20)])
    best = x[int(np.argmin(fit))]

    def f(z: np.ndarray) -> float:
        t = np.abs(z) + 1e-9
        t = (t / t.sum()).reshape(1, 3)
        return float(poly353.feasible_scale(model, w, t, limits)[0])

    res = minimize(f, best, method="Nelder-Mead", options={"xatol": 1e-7, "fatol": 1e-9, "maxiter": 2000})
    t = np.abs(res.x) + 1e-9
    times, traj = poly353.make_feasible(model, w, t / t.sum(), limits)
    return times, traj.duration
