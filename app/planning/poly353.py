"""The 3-5-3 piecewise polynomial (paper eq. 9): cubic, quintic, cubic through start, two via points and
goal, at rest at both ends, position, velocity and acceleration continuous at the via points, one set of
segment times (t1, t2, t3) for all six joints.

With zero velocity and acceleration at the start, the first cubic is q0 + k·τ³ with k fixed by the first
via point; the last cubic is its mirror. So the times alone fix everything: the via states follow, and
the quintic is the Hermite quintic between them. All of it is closed form and vectorised over many time
triples at once (the swarm's particles).

Scaling every time by λ scales velocity by 1/λ and acceleration by 1/λ² (and the TCP speed by 1/λ), so
for any time ratios the smallest feasible scale is known exactly: `feasible_scale`.

`joint_peaks`, `joint_scale`, `tcp_peak` and the 1 kHz check of `stretch_for_tcp` (and the swarm's inner
loop, see pso) run in the C kernel `_plan353c` (built by `python -m app.build`) where it is
built; the numpy functions (`_joint_peaks_py`, `_joint_scale_py`, `_tcp_peak_py`, with `quintic_peaks` and
`coefficients`, and the grid of JointTrajectory) stay the readable reference and the fallback (`KERNEL`
says which runs). The TCP speeds and the acceleration peaks agree bit for bit, the velocity peaks (whose
extrema the kernel finds by another root method) to ~1e-14 relative.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.build import PLAN353C, load_kernel
from app.errors import NoPath, OutOfLimits
from app.kinematics.fk import tool_velocity_batch
from app.kinematics.model import ArmModel
from app.planning.trajectory import JointTrajectory, PolySegment

TCP_SAMPLES = 12  # per segment, for the TCP speed inside the optimisers; the final check is at 1 kHz


_plan353c = load_kernel(PLAN353C)[0]  # None: not built or stale, so the numpy reference runs
KERNEL = "python" if _plan353c is None else "c"  # which runs the planning's inner loops, for the benchmark


@dataclass(frozen=True)
class Limits:
    velocity: np.ndarray
    acceleration: np.ndarray
    tcp_speed: float

    @classmethod
    def of(cls, model: ArmModel) -> Limits:
        return cls(model.max_velocity, model.max_acceleration, model.max_tcp_speed)


def validate(model: ArmModel, waypoints: np.ndarray, limits: Limits) -> np.ndarray:
    """Waypoints (4, 6) inside the joint ranges, finite; limits positive. ValueError says what is wrong."""
    w = np.asarray(waypoints, dtype=float)
    if w.shape != (4, 6):
        raise ValueError(f"expected 4 points (start, 2 via, goal) of 6 joint angles, got shape {w.shape}")
    if not np.all(np.isfinite(w)):
        raise ValueError("joint angles must be finite numbers")
    out = (w < model.lower - 1e-9) | (w > model.upper + 1e-9)
    if out.any():
        i, j = np.argwhere(out)[0]
        name = ("start", "via 1", "via 2", "goal")[i]
        raise OutOfLimits(f"{name}: J{j + 1} = {np.degrees(w[i, j]):.1f}° is outside "
                         f"[{np.degrees(model.lower[j]):.0f}°, {np.degrees(model.upper[j]):.0f}°]")
    for name, v in (("velocity", limits.velocity), ("acceleration", limits.acceleration)):
        v = np.asarray(v, dtype=float)
        if v.shape != (6,) or not np.all(np.isfinite(v)) or np.any(v <= 0):
            raise ValueError(f"{name} limits must be 6 positive numbers, got {v.tolist()}")
    if not (np.isfinite(limits.tcp_speed) and limits.tcp_speed > 0):
        raise ValueError(f"the TCP speed limit must be positive, got {limits.tcp_speed}")
    return w


def coefficients(w: np.ndarray, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ascending-power coefficients in local time for times (P, 3): (P, 6, 4), (P, 6, 6), (P, 6, 4).

    Cubes and higher powers are plain products (t * t * t), not x**3: numpy's pow is SIMD code whose last
    bit depends on the CPU, and the C kernel repeats these products bit for bit (which matters where the
    evaluation is ill-conditioned: extreme time ratios)."""
    t1, t2, t3 = (times[:, i : i + 1] for i in range(3))
    q0, q1, q2, q3 = w
    h1, h3 = q1 - q0, q3 - q2
    k1, k3 = h1 / (t1 * t1 * t1), h3 / (t3 * t3 * t3)
    v1, a1 = 3.0 * h1 / t1, 6.0 * h1 / t1**2
    v2, a2 = 3.0 * h3 / t3, -6.0 * h3 / t3**2
    p = times.shape[0]
    c1 = np.zeros((p, 6, 4))
    c1[..., 0], c1[..., 3] = q0, k1
    c3 = np.zeros((p, 6, 4))
    c3[..., 0], c3[..., 1], c3[..., 2], c3[..., 3] = q2, 3.0 * k3 * t3**2, -3.0 * k3 * t3, k3
    h, T = q2 - q1, t2
    c2 = np.empty((p, 6, 6))
    c2[..., 0], c2[..., 1], c2[..., 2] = q1, v1, a1 / 2.0
    T3 = T * T * T
    T4 = T3 * T
    T5 = T4 * T
    c2[..., 3] = (20 * h - (8 * v2 + 12 * v1) * T - (3 * a1 - a2) * T**2) / (2 * T3)
    c2[..., 4] = (-30 * h + (14 * v2 + 16 * v1) * T + (3 * a1 - 2 * a2) * T**2) / (2 * T4)
    c2[..., 5] = (12 * h - 6 * (v2 + v1) * T + (a2 - a1) * T**2) / (2 * T5)
    return c1, c2, c3


def _real_roots_01(c: np.ndarray) -> np.ndarray:
    """Real roots in (0, 1) of polynomials with ascending coefficients c (M, deg+1), deg ≤ 3, NaN-padded
    to (M, 3). Closed form (trigonometric / Cardano for cubics); a degenerate leading coefficient falls
    back to the lower degree. A root's small error moves the extremum's value only to second order."""
    m, n = c.shape
    out = np.full((m, 3), np.nan)
    scale = np.max(np.abs(c), axis=1, keepdims=True)
    cn = c / np.where(scale > 0, scale, 1.0)
    lead3 = n == 4
    with np.errstate(all="ignore"):
        if lead3:
            a3 = cn[:, 3]
            cubic = np.abs(a3) > 1e-9
            aa = np.where(cubic, a3, 1.0)
            b, cc, d = cn[:, 2] / aa, cn[:, 1] / aa, cn[:, 0] / aa
            p = cc - b * b / 3.0
            q = 2.0 * b**3 / 27.0 - b * cc / 3.0 + d
            disc = q * q / 4.0 + p**3 / 27.0
            shift = -b / 3.0
            three = disc < 0.0
            rr = np.sqrt(np.maximum(-p / 3.0, 0.0))
            phi = np.arccos(np.clip(-q / (2.0 * np.where(three, rr**3, 1.0)), -1.0, 1.0)) / 3.0
            sq = np.sqrt(np.maximum(disc, 0.0))
            one = np.cbrt(-q / 2.0 + sq) + np.cbrt(-q / 2.0 - sq) + shift
            for k in range(3):
                trig = 2.0 * rr * np.cos(phi - 2.0 * np.pi * k / 3.0) + shift
                out[:, k] = np.where(three, trig, one if k == 0 else np.nan)
            out[~cubic] = np.nan
        else:
            cubic = np.zeros(m, dtype=bool)
        qa = cn[:, 2] if n >= 3 else np.zeros(m)
        quad = ~cubic & (np.abs(qa) > 1e-9)
        b1, c0 = cn[:, 1], cn[:, 0]
        disc = b1 * b1 - 4.0 * qa * c0
        sq = np.sqrt(np.where(disc >= 0, disc, np.nan))
        qq = -0.5 * (b1 + np.copysign(sq, b1))  # the numerically stable pair
        out[:, 0] = np.where(quad, qq / np.where(quad, qa, 1.0), out[:, 0])
        out[:, 1] = np.where(quad, c0 / np.where(qq != 0, qq, np.nan), out[:, 1])
        lin = ~cubic & ~quad & (np.abs(b1) > 1e-12)
        out[:, 0] = np.where(lin, -c0 / np.where(lin, b1, 1.0), out[:, 0])
    return np.where((out > 0.0) & (out < 1.0), out, np.nan)


def _poly_at(c: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Ascending coefficients c (M, n) at points x (M, K)."""
    y = np.zeros_like(x)
    for k in range(c.shape[1] - 1, -1, -1):
        y = y * x + c[:, k : k + 1]
    return y


def quintic_peaks(c2: np.ndarray, t2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact max |velocity| and max |acceleration| of the quintic segments: (P, 6) each.

    In normalised time u = τ/T, the velocity's extrema are at the roots of its derivative (a cubic),
    the acceleration's at the roots of the jerk (a quadratic), or at the ends.
    """
    p = c2.shape[0]
    T = t2.reshape(p, 1, 1)
    pw = np.ones((p, 1, 6))
    pw[..., 1:] = T
    pw = np.cumprod(pw, axis=2)  # T**k as the products T·T·…, as in `coefficients`
    cu = (c2 * pw).reshape(-1, 6)  # coefficients in u
    vel = cu[:, 1:] * np.arange(1, 6)  # dq/du, degree 4
    acc = vel[:, 1:] * np.arange(1, 5)  # degree 3
    jerk = acc[:, 1:] * np.arange(1, 4)  # degree 2
    ends = np.array([0.0, 1.0])
    uv = np.concatenate([np.broadcast_to(ends, (cu.shape[0], 2)), _real_roots_01(acc)], axis=1)
    ua = np.concatenate([np.broadcast_to(ends, (cu.shape[0], 2)), _real_roots_01(jerk)], axis=1)
    vmax = np.nanmax(np.abs(_poly_at(vel, np.nan_to_num(uv, nan=0.0))), axis=1).reshape(p, 6)
    amax = np.nanmax(np.abs(_poly_at(acc, np.nan_to_num(ua, nan=0.0))), axis=1).reshape(p, 6)
    return vmax / T[:, :, 0], amax / T[:, :, 0] ** 2


def _joint_peaks_py(w: np.ndarray, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`joint_peaks` in numpy: the reference of the kernel's, and its fallback."""
    t1, t3 = times[:, 0:1], times[:, 2:3]
    h1, h3 = np.abs(w[1] - w[0]), np.abs(w[3] - w[2])
    _, c2, _ = coefficients(w, times)
    vq, aq = quintic_peaks(c2, times[:, 1])
    vmax = np.maximum(np.maximum(3 * h1 / t1, 3 * h3 / t3), vq)
    amax = np.maximum(np.maximum(6 * h1 / t1**2, 6 * h3 / t3**2), aq)
    return vmax, amax


def _tcp_peak_py(model: ArmModel, w: np.ndarray, times: np.ndarray, samples: int = TCP_SAMPLES) -> np.ndarray:
    """`tcp_peak` in numpy: the reference of the kernel's, and its fallback."""
    p = times.shape[0]
    c1, c2, c3 = coefficients(w, times)
    u = np.linspace(0.0, 1.0, samples)
    qs, qds = [], []
    for c, i in ((c1, 0), (c2, 1), (c3, 2)):
        tau = times[:, i : i + 1] * u  # (P, S)
        q = np.zeros((p, 6, samples))
        qd = np.zeros_like(q)
        for k in range(c.shape[2] - 1, -1, -1):
            qd = qd * tau[:, None, :] + q
            q = q * tau[:, None, :] + c[:, :, k : k + 1]
        qs.append(q)
        qds.append(qd)
    q = np.concatenate(qs, axis=2).transpose(0, 2, 1).reshape(-1, 6)
    qd = np.concatenate(qds, axis=2).transpose(0, 2, 1).reshape(-1, 6)
    speed = np.linalg.norm(tool_velocity_batch(model, q, qd), axis=1).reshape(p, -1)
    return speed.max(axis=1)


def _joint_scale_py(w: np.ndarray, times: np.ndarray, limits: Limits) -> np.ndarray:
    """`joint_scale` in numpy: the reference of the kernel's, and its fallback."""
    vmax, amax = _joint_peaks_py(w, times)
    lv = np.max(vmax / limits.velocity, axis=1)
    la = np.sqrt(np.max(amax / limits.acceleration, axis=1))
    return np.maximum(lv, la)


# --- the kernel's entries: the same functions, the inputs packed for _plan353c --------------------------

def _move(w: np.ndarray, limits: Limits | None) -> np.ndarray:
    """The kernel's view of a move: waypoints (4×6), velocity and acceleration limits, TCP speed limit."""
    if limits is None:  # the peaks need no limits
        return np.concatenate([w.ravel(), np.ones(13)])
    return np.concatenate([w.ravel(), np.asarray(limits.velocity, dtype=float).ravel(),
                           np.asarray(limits.acceleration, dtype=float).ravel(), [float(limits.tcp_speed)]])


_last_chain: tuple[ArmModel, int, np.ndarray] | None = None


def _chain(model: ArmModel, samples: int) -> np.ndarray:
    """The kernel's view of the arm (the constants of tool_velocity_batch) and the sample points, kept for
    the model of the previous call."""
    global _last_chain
    if _last_chain is not None and _last_chain[0] is model and _last_chain[1] == samples:
        return _last_chain[2]
    ca = [float(np.cos(model.alpha[i])) for i in range(6)]
    sa = [float(np.sin(model.alpha[i])) for i in range(6)]
    head = [*ca, *sa, *(float(v) for v in model.a), *(float(v) for v in model.d),
            *(float(v) for v in model.offset), *(float(v) for v in model.T_flange_tool[:3, 3]), float(samples)]
    chain = np.concatenate([head, np.linspace(0.0, 1.0, samples)])
    _last_chain = (model, samples, chain)
    return chain


def _kernel_inputs(w: np.ndarray, times: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """w and times as the kernel reads them (float64, C order), or None where their shapes are not
    (4, 6) and (P, 3): such inputs go to the reference, which behaves with them as it always did."""
    w, times = np.asarray(w), np.asarray(times)
    if w.shape != (4, 6) or times.ndim != 2 or times.shape[1] != 3:
        return None
    return np.ascontiguousarray(w, dtype=float), np.ascontiguousarray(times, dtype=float)


def joint_peaks(w: np.ndarray, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact max |qd| and |qdd| per joint over the whole trajectory, (P, 6) each."""
    inputs = None if _plan353c is None else _kernel_inputs(w, times)
    if inputs is None:
        return _joint_peaks_py(w, times)
    w, times = inputs
    vmax, amax = np.empty((times.shape[0], 6)), np.empty((times.shape[0], 6))
    _plan353c.peaks(_move(w, None), times, vmax, amax)
    return vmax, amax


def joint_scale(w: np.ndarray, times: np.ndarray, limits: Limits) -> np.ndarray:
    """Smallest λ (P,) with every joint's |qd| ≤ v_max and |qdd| ≤ a_max after times·λ."""
    inputs = None if _plan353c is None else _kernel_inputs(w, times)
    if inputs is None:
        return _joint_scale_py(w, times, limits)
    w, times = inputs
    out = np.empty(times.shape[0])
    _plan353c.joint_scale(_move(w, limits), times, out)
    return out


def tcp_peak(model: ArmModel, w: np.ndarray, times: np.ndarray, samples: int = TCP_SAMPLES) -> np.ndarray:
    """Max TCP speed over `samples` points per segment (ends included), (P,)."""
    inputs = None if _plan353c is None or samples < 1 else _kernel_inputs(w, times)
    if inputs is None:
        return _tcp_peak_py(model, w, times, samples)
    w, times = inputs
    out = np.empty(times.shape[0])
    _plan353c.tcp_peak(_move(w, None), _chain(model, samples), times, out)
    return out


def pack(model: ArmModel, w: np.ndarray, limits: Limits, samples: int = TCP_SAMPLES
         ) -> tuple[np.ndarray, np.ndarray] | None:
    """The kernel's inputs for one move, (move, chain), for the swarm to pack once (pso.swarm); None where
    the kernel is not built or cannot take them (no TCP samples, waypoints not 4×6)."""
    if _plan353c is None or samples < 1 or np.shape(w) != (4, 6):
        return None
    return _move(np.asarray(w, dtype=float), limits), _chain(model, samples)


def feasible_scale(model: ArmModel, w: np.ndarray, times: np.ndarray, limits: Limits,
                   samples: int = TCP_SAMPLES) -> np.ndarray:
    """Smallest λ (P,) that makes times·λ satisfy the joint limits and the (sampled) TCP speed limit."""
    return np.maximum(joint_scale(w, times, limits), tcp_peak(model, w, times, samples) / limits.tcp_speed)


def trajectory(w: np.ndarray, times: np.ndarray) -> JointTrajectory:
    """The 3-5-3 JointTrajectory for one time triple (3,)."""
    c1, c2, c3 = coefficients(w, np.asarray(times, dtype=float).reshape(1, 3))
    return JointTrajectory((PolySegment(c1[0], float(times[0])), PolySegment(c2[0], float(times[1])),
                            PolySegment(c3[0], float(times[2]))))


def make_feasible(model: ArmModel, w: np.ndarray, times: np.ndarray, limits: Limits,
                  rate: float = 1000.0) -> tuple[np.ndarray, JointTrajectory]:
    """Scale a time triple to the joint limits exactly (shorter or longer), then stretch it until the TCP
    speed checked at `rate` Hz is within its limit: feasible wherever the control loop samples it."""
    times = np.asarray(times, dtype=float).reshape(1, 3)
    return stretch_for_tcp(model, w, times[0] * joint_scale(w, times, limits)[0], limits, rate)


def _grid_tcp_peak(model: ArmModel, w: np.ndarray, times: np.ndarray, traj: JointTrajectory, limits: Limits,
                   rate: float) -> float:
    """Max TCP speed of traj (the 3-5-3 of `times`) where traj.grid(rate) samples it: the kernel's where it
    is built and the grid is of a sane size, else numpy's."""
    if _plan353c is not None and np.shape(w) == (4, 6) and np.size(times) == 3 and 0 < traj.duration * rate < 1e8:
        return _plan353c.grid_tcp_peak(_move(np.asarray(w, dtype=float), limits), _chain(model, TCP_SAMPLES),
                                       np.ascontiguousarray(times, dtype=float).reshape(1, 3), float(rate))
    _, q, qd, _ = traj.grid(rate)
    return float(np.linalg.norm(tool_velocity_batch(model, q, qd), axis=1).max())


def stretch_for_tcp(model: ArmModel, w: np.ndarray, times: np.ndarray, limits: Limits,
                    rate: float = 1000.0) -> tuple[np.ndarray, JointTrajectory]:
    """Stretch (never shrink) a time triple until the TCP speed sampled at `rate` Hz is within its limit."""
    times = np.asarray(times, dtype=float)
    for _ in range(20):
        traj = trajectory(w, times)
        tcp = _grid_tcp_peak(model, w, times, traj, limits, rate)
        if tcp <= limits.tcp_speed:
            return times, traj
        # Speeds scale with 1/λ; the margin covers the samples moving when the times stretch.
        times = times * (tcp / limits.tcp_speed) * (1.0 + 1e-9)
    raise NoPath("could not meet the TCP speed limit")  # pragma: no cover - speeds scale exactly
