"""Closed-form inverse kinematics of the SJ603-A (Pieper: the axes of J4–J6 meet in the wrist centre).

The arm part (J1–J3) follows Craig's solution of the elbow manipulator: two shoulder branches (J1 and
J1 + π), two elbow branches (the sign of the root in J3). The wrist part: with R36 = R03ᵀ·R06 and the
MD-H alphas of this arm, R36·Rx(π/2) = Ry(θ4)·Rz(θ5)·Ry(θ6), a Y-Z-Y Euler triple with two branches
(θ5 and −θ5). 2 × 2 × 2 = 8 branches; each is numbered by bits: 1 = shoulder back, 2 = elbow down,
4 = wrist flipped.

Singular poses get a deterministic choice, taken from `ref` (the current joint state, or zeros):
- shoulder singularity (wrist centre on the J1 axis): J1 is free; J1 = ref[0] (and ref[0] + π);
- wrist singularity (θ5 ≈ 0): only θ4 + θ6 is fixed; θ4 = ref[3] and θ6 takes the rest.

Every solution is wrapped into the joint ranges where a representative fits; a joint whose range is
wider than 2π (J6: ±360°) gives one solution per representative that fits.

The scalar path (`solve`) runs in the C kernel `_ikc` (built by `python -m app.build`), a
line-by-line transcription of `_solve_py`, which stays the readable reference and the fallback where the
kernel is not built (`KERNEL` says which runs). `_solve_py` is plain Python floats: for one pose that is
faster than numpy, whose per-call overhead would dominate. `solve_batch` is the vectorised numpy path for
many poses.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from math import atan2, cos, sin, sqrt
from typing import NamedTuple

import numpy as np

from app.build import IKC, load_kernel
from app.errors import OutOfLimits, Unreachable  # the planning family (app.errors), re-exported: ik.Unreachable
from app.kinematics.model import ArmModel

_ikc = load_kernel(IKC)[0]  # None: not built or stale, so `_solve_py` runs
KERNEL = "python" if _ikc is None else "c"  # which runs `solve`, for the benchmark's report

PI = math.pi
TWO_PI = 2.0 * math.pi
_LIMIT_TOL = 1e-9
_SING = 1e-9  # below this |sin θ5| or wrist-centre radius (m) a singularity's choice applies


class IKSolution(NamedTuple):
    q: tuple[float, float, float, float, float, float]
    within_limits: bool
    branch: int


class _Solver:
    """Constants of one model, unpacked to floats once."""

    __slots__ = ("a2", "a3", "d1", "d3", "d4", "d6", "off", "lo", "hi", "wide", "rtf", "wvec", "rot_tool",
                 "model", "kernel")

    def __init__(self, model: ArmModel) -> None:
        self.model = model
        self.a2, self.a3 = float(model.a[2]), float(model.a[3])
        self.d1, self.d3, self.d4, self.d6 = (float(model.d[i]) for i in (0, 2, 3, 5))
        self.off = tuple(float(x) for x in model.offset)
        self.lo = tuple(float(x) - _LIMIT_TOL for x in model.lower)
        self.hi = tuple(float(x) + _LIMIT_TOL for x in model.upper)
        self.wide = tuple(j for j in range(6) if model.upper[j] - model.lower[j] >= TWO_PI - 1e-12)
        # T_tool_flange: the flange from the tool; the wrist centre is the flange origin moved −d6 along z6.
        t_tf = np.linalg.inv(model.T_flange_tool)
        self.rtf = tuple(tuple(float(x) for x in row) for row in t_tf[:3, :3])
        self.rot_tool = not np.allclose(t_tf[:3, :3], np.eye(3), atol=1e-15)
        w = t_tf[:3, :3] @ np.array([0.0, 0.0, -self.d6]) + t_tf[:3, 3]
        self.wvec = tuple(float(x) for x in w)
        # These constants packed for the C kernel once, so that it looks nothing up per call.
        self.kernel = None if _ikc is None else _ikc.pack(self)


_cache: dict[int, _Solver] = {}


def _solver(model: ArmModel) -> _Solver:
    s = _cache.get(id(model))
    if s is None or s.model is not model:
        s = _cache[id(model)] = _Solver(model)
    return s


def _fit(x: float, lo: float, hi: float) -> tuple[float, bool]:
    """x wrapped into [−π, π), then moved one turn into [lo, hi] where that fits."""
    x = (x + PI) % TWO_PI - PI
    if x < lo:
        x += TWO_PI
    elif x > hi:
        x -= TWO_PI
    if lo <= x <= hi:
        return x, True
    return (x + PI) % TWO_PI - PI, False


def solve(model: ArmModel, pose: np.ndarray, frame: str = "tool",
          ref: Sequence[float] | None = None) -> list[IKSolution]:
    """Every closed-form solution for T_base_<frame> = pose (a rigid transform), in branch order.

    Each branch appears once per representative that fits the ranges, or once (wrapped to [−π, π),
    within_limits False) where none fits. Raises Unreachable when the wrist centre is out of reach.
    Runs the C kernel where it is built (the same results as `_solve_py`, bit for bit), else `_solve_py`.
    """
    return _kernel_solve(model, pose, frame, ref)


def _solve_py(model: ArmModel, pose: np.ndarray, frame: str = "tool",
              ref: Sequence[float] | None = None) -> list[IKSolution]:
    """`solve` in Python: the reference that the C kernel `_ikc` transcribes, and its fallback."""
    s = _solver(model)
    rows = pose.tolist() if isinstance(pose, np.ndarray) else [list(r) for r in pose]
    if len(rows) != 4 or len(rows[0]) != 4 or len(rows[1]) != 4 or len(rows[2]) != 4:
        raise ValueError("pose must be a 4×4 homogeneous transform")
    (r00, r01, r02, px), (r10, r11, r12, py), (r20, r21, r22, pz) = rows[0], rows[1], rows[2]
    chk = r00 + r01 + r02 + r10 + r11 + r12 + r20 + r21 + r22 + px + py + pz
    if chk - chk != 0.0:
        raise ValueError("pose contains NaN or infinite values")
    if frame == "tool":
        # Wrist centre: p_tool + R_tool·w; flange axes: R_tool·R_tool_flange.
        w0, w1, w2 = s.wvec
        wx = px + r00 * w0 + r01 * w1 + r02 * w2
        wy = py + r10 * w0 + r11 * w1 + r12 * w2
        wz = pz + r20 * w0 + r21 * w1 + r22 * w2 - s.d1
        if s.rot_tool:
            (t00, t01, t02), (t10, t11, t12), (t20, t21, t22) = s.rtf
            r00, r01, r02, r10, r11, r12, r20, r21, r22 = (
                r00 * t00 + r01 * t10 + r02 * t20, r00 * t01 + r01 * t11 + r02 * t21,
                r00 * t02 + r01 * t12 + r02 * t22, r10 * t00 + r11 * t10 + r12 * t20,
                r10 * t01 + r11 * t11 + r12 * t21, r10 * t02 + r11 * t12 + r12 * t22,
                r20 * t00 + r21 * t10 + r22 * t20, r20 * t01 + r21 * t11 + r22 * t21,
                r20 * t02 + r21 * t12 + r22 * t22,
            )
    elif frame == "flange":
        d6 = s.d6
        wx, wy, wz = px - d6 * r02, py - d6 * r12, pz - d6 * r22 - s.d1
    else:
        raise ValueError(f"frame must be 'tool' or 'flange', got {frame!r}")
    if ref is None:
        ref1 = ref4 = 0.0
    elif len(ref) != 6:
        raise ValueError(f"expected 6 joint angles for the current state, got {len(ref)}")
    else:
        ref1, ref4 = float(ref[0]), float(ref[3])

    a2, a3, d3, d4 = s.a2, s.a3, s.d3, s.d4
    o0, o1, o2, o3, o4, o5 = s.off
    lo, hi, wide = s.lo, s.hi, s.wide
    only6 = wide == (5,)
    lo0, lo1, lo2, lo3, lo4, lo5 = lo
    hi0, hi1, hi2, hi3, hi4, hi5 = hi
    # Shoulder: J1.
    rho2 = wx * wx + wy * wy - d3 * d3
    if rho2 < -1e-12:
        raise Unreachable(f"wrist centre is {sqrt(wx * wx + wy * wy):.4f} m from the J1 axis, "
                          f"closer than the shoulder offset {abs(d3):.4f} m")
    rho = sqrt(rho2) if rho2 > 0.0 else 0.0
    if rho < _SING and abs(d3) < _SING:
        t1s = (ref1 + o0, ref1 + o0 + PI)
    else:
        phi = atan2(wy, wx)
        t1s = (phi - atan2(d3, rho), phi - atan2(d3, -rho))
    # Elbow: J3.
    k = (wx * wx + wy * wy + wz * wz - a2 * a2 - a3 * a3 - d3 * d3 - d4 * d4) / (2.0 * a2)
    root2 = a3 * a3 + d4 * d4 - k * k
    if root2 < 0.0:
        if root2 < -1e-10:
            dist = sqrt(wx * wx + wy * wy + wz * wz)
            lo_r, hi_r = s.model.reach
            raise Unreachable(f"wrist centre is {dist:.4f} m from the shoulder; the arm reaches "
                              f"{lo_r:.4f} to {hi_r:.4f} m")
        root2 = 0.0
    root = sqrt(root2)
    base3 = atan2(a3, d4)
    t3s = (base3 - atan2(k, root), base3 - atan2(k, -root))
    elbows = [(t3, cos(t3), sin(t3), *_fit(t3 - o2, lo2, hi2)) for t3 in t3s]

    # R03ᵀ·R06·Rx(π/2) = Rz(θ23)ᵀ·A with A = Rx(π/2)·Rz(θ1)ᵀ·R06·Rx(π/2): rows of A from the shoulder
    # alone (row 1 not even that), so each elbow branch only turns them by θ23.
    a10, a11, a12 = -r20, -r22, r21
    new = tuple.__new__
    out: list[IKSolution] = []
    append = out.append
    for ib in (0, 1):
        t1 = t1s[ib]
        c1, s1 = cos(t1), sin(t1)
        q1, ok1 = _fit(t1 - o0, lo0, hi0)
        ie = 0
        u = c1 * wx + s1 * wy
        a00, a01, a02 = c1 * r00 + s1 * r10, c1 * r02 + s1 * r12, -(c1 * r01 + s1 * r11)
        a21 = c1 * r12 - s1 * r02
        for t3, c3, s3, q3, ok3 in elbows:
            t23 = atan2((-a3 - a2 * c3) * wz - u * (d4 - a2 * s3), (a2 * s3 - d4) * wz + (a3 + a2 * c3) * u)
            q2 = (t23 - t3 - o1 + PI) % TWO_PI - PI
            if q2 < lo1:
                q2 += TWO_PI
            elif q2 > hi1:
                q2 -= TWO_PI
            ok2 = lo1 <= q2 <= hi1
            if not ok2:
                q2 = (q2 + PI) % TWO_PI - PI
            c23, s23 = cos(t23), sin(t23)
            m10 = c23 * a10 - s23 * a00
            m11 = c23 * a11 - s23 * a01
            m12 = c23 * a12 - s23 * a02
            sb = sqrt(m10 * m10 + m12 * m12)
            if sb > _SING:
                t5 = atan2(sb, m11)
                t4 = atan2(a21, -(c23 * a01 + s23 * a11))
                t6 = atan2(m12, m10)
            else:
                m00 = c23 * a00 + s23 * a10
                m02 = c23 * a02 + s23 * a12
                t4 = ref4 + o3
                if m11 > 0.0:  # Ry(θ4 + θ6)
                    t5, t6 = 0.0, atan2(m02, m00) - t4
                else:  # Rz(π)·Ry(θ6 − θ4)
                    t5, t6 = PI, atan2(-m02, -m00) + t4
            arm_ok = ok1 and ok2 and ok3
            w4 = (t4 - o3 + PI) % TWO_PI - PI
            w5 = (t5 - o4 + PI) % TWO_PI - PI
            w6 = (t6 - o5 + PI) % TWO_PI - PI
            f4 = w4 - PI if w4 >= 0.0 else w4 + PI
            f5 = (PI - t5 - o4) % TWO_PI - PI
            f6 = w6 - PI if w6 >= 0.0 else w6 + PI
            branch = ib | (ie << 1)
            ie = 1
            # Both wrist branches, inlined: this is the hot path, where a call per joint doubles the time.
            for b4, b5, b6, br in ((w4, w5, w6, branch), (f4, f5, f6, branch | 4)):
                q4, q5, q6 = b4, b5, b6
                if q4 < lo3:
                    q4 += TWO_PI
                elif q4 > hi3:
                    q4 -= TWO_PI
                if q5 < lo4:
                    q5 += TWO_PI
                elif q5 > hi4:
                    q5 -= TWO_PI
                if q6 < lo5:
                    q6 += TWO_PI
                elif q6 > hi5:
                    q6 -= TWO_PI
                if arm_ok and lo3 <= q4 <= hi3 and lo4 <= q5 <= hi4 and lo5 <= q6 <= hi5:
                    if only6:  # J6 alone turns more than once (the SJ603-A): its other representatives
                        if q6 - TWO_PI >= lo5:
                            append(new(IKSolution, ((q1, q2, q3, q4, q5, q6 - TWO_PI), True, br)))
                        append(new(IKSolution, ((q1, q2, q3, q4, q5, q6), True, br)))
                        if q6 + TWO_PI <= hi5:
                            append(new(IKSolution, ((q1, q2, q3, q4, q5, q6 + TWO_PI), True, br)))
                    elif wide:
                        for q in _representatives((q1, q2, q3, q4, q5, q6), wide, lo, hi):
                            append(new(IKSolution, (q, True, br)))
                    else:
                        append(new(IKSolution, ((q1, q2, q3, q4, q5, q6), True, br)))
                else:
                    append(new(IKSolution, ((q1, q2, q3, b4, b5, b6), False, br)))
    return out


if _ikc is None:
    _kernel_solve = _solve_py
else:
    # The kernel builds and raises these; poses it does not read itself (not a float64 4×4 array or
    # nested lists of floats) it hands to _solve_py; a model's constants it takes from its _Solver.
    _ikc.init(IKSolution, Unreachable, np.ndarray, _solve_py, lambda model: _solver(model).kernel)
    _kernel_solve = _ikc.solve


def _representatives(q: tuple[float, ...], wide: tuple[int, ...], lo: tuple[float, ...],
                     hi: tuple[float, ...]) -> list[tuple[float, ...]]:
    """q and its variants whose joints in `wide` (ranges over 2π, within ±2π) differ by a turn, in range."""
    out = [q]
    for j in wide:
        nxt = []
        for base in out:
            x = base[j]
            if x - TWO_PI >= lo[j]:
                nxt.append(base[:j] + (x - TWO_PI,) + base[j + 1:])
            nxt.append(base)
            if x + TWO_PI <= hi[j]:
                nxt.append(base[:j] + (x + TWO_PI,) + base[j + 1:])
        out = nxt
    return out


def distance(model: ArmModel, q: Sequence[float], current: Sequence[float]) -> float:
    """Weighted joint distance used to choose a solution."""
    w = model.weights
    return float(sum(w[i] * (q[i] - current[i]) ** 2 for i in range(6)))


def select(model: ArmModel, solutions: list[IKSolution], current: Sequence[float]) -> IKSolution:
    """The solution within limits nearest to `current`; OutOfLimits (saying which joints) if none."""
    best, best_d = None, math.inf
    w0, w1, w2, w3, w4, w5 = (float(x) for x in model.weights)
    c0, c1, c2, c3, c4, c5 = (float(x) for x in current)
    for sol in solutions:
        if not sol.within_limits:
            continue
        q = sol.q
        d = (w0 * (q[0] - c0) ** 2 + w1 * (q[1] - c1) ** 2 + w2 * (q[2] - c2) ** 2
             + w3 * (q[3] - c3) ** 2 + w4 * (q[4] - c4) ** 2 + w5 * (q[5] - c5) ** 2)
        if d < best_d:
            best, best_d = sol, d
    if best is None:
        raise OutOfLimits("reachable, but no IK branch is within the joint ranges: "
                          + "; ".join(f"branch {s.branch}: {_violations(model, s.q)}" for s in solutions))
    return best


def _violations(model: ArmModel, q: Sequence[float]) -> str:
    parts = []
    for j in range(6):
        lo, hi = model.lower[j], model.upper[j]
        if not lo - _LIMIT_TOL <= q[j] <= hi + _LIMIT_TOL:
            parts.append(f"J{j + 1} {math.degrees(q[j]):.1f}° outside "
                         f"[{math.degrees(lo):.0f}°, {math.degrees(hi):.0f}°]")
    return ", ".join(parts)


def ik(model: ArmModel, pose: np.ndarray, current: Sequence[float] | None = None,
       frame: str = "tool") -> np.ndarray:
    """The joint angles the arm should take for `pose`: the valid solution nearest `current`."""
    cur = model.home if current is None else current
    return np.array(select(model, solve(model, pose, frame, ref=cur), cur).q)


def solve_batch(model: ArmModel, poses: np.ndarray, frame: str = "tool") -> tuple[np.ndarray, np.ndarray,
                                                                                   np.ndarray]:
    """Vectorised IK of N poses (N, 4, 4): the same branches as `solve`, for workspace studies.

    Returns q (N, 8, 6) in branch order, `valid` (N, 8) (reachable and within the ranges, each joint moved
    into its range where a turn fits; a joint whose range is over 2π keeps its value in [−π, π)) and
    `reachable` (N,). Singular poses take the zero-reference choices of `solve`.
    """
    s = _solver(model)
    p = np.asarray(poses, dtype=float)
    if p.ndim != 3 or p.shape[1:] != (4, 4):
        raise ValueError(f"poses must be (N, 4, 4), got {p.shape}")
    n = p.shape[0]
    # One contiguous row per matrix element: strided views of (N, 4, 4) cost several times more per op.
    e = np.ascontiguousarray(p[:, :3, :].reshape(n, 12).T)
    r00, r01, r02, px, r10, r11, r12, py, r20, r21, r22, pz = e
    if frame == "tool":
        w0, w1, w2 = s.wvec
        wx = px + r00 * w0 + r01 * w1 + r02 * w2
        wy = py + r10 * w0 + r11 * w1 + r12 * w2
        wz = pz + r20 * w0 + r21 * w1 + r22 * w2 - s.d1
        if s.rot_tool:
            t = np.array(s.rtf)
            rr = np.stack([r00, r01, r02, r10, r11, r12, r20, r21, r22]).reshape(3, 3, n)
            r00, r01, r02, r10, r11, r12, r20, r21, r22 = np.einsum("ikn,kj->ijn", rr, t).reshape(9, n)
    elif frame == "flange":
        wx, wy, wz = px - s.d6 * r02, py - s.d6 * r12, pz - s.d6 * r22 - s.d1
    else:
        raise ValueError(f"frame must be 'tool' or 'flange', got {frame!r}")
    a2, a3, d3, d4 = s.a2, s.a3, s.d3, s.d4
    o = s.off
    lo, hi = s.lo, s.hi

    def fit(x: np.ndarray, j: int) -> tuple[np.ndarray, np.ndarray | bool]:
        x += PI
        np.remainder(x, TWO_PI, out=x)
        x -= PI
        if hi[j] - lo[j] >= TWO_PI:
            return x, True
        # A turn can only help where the range pokes out of [−π, π).
        if hi[j] > PI:
            x = np.where(x < lo[j], x + TWO_PI, x)
        if lo[j] < -PI:
            x = np.where(x > hi[j], x - TWO_PI, x)
        return x, (x >= lo[j]) & (x <= hi[j])

    # Shoulder: θ1 = φ − atan2(d3, ±ρ); its cosine and sine follow without trigonometry.
    r2 = wx * wx + wy * wy
    rho2 = r2 - d3 * d3
    rho = np.sqrt(np.maximum(rho2, 0.0))
    phi = np.arctan2(wy, wx)
    sing1 = r2 < _SING * _SING
    inv_r2 = 1.0 / np.where(sing1, 1.0, r2)
    shoulders = []
    for sgn in (1.0, -1.0):
        t1 = phi - np.arctan2(d3, sgn * rho)
        c1 = (sgn * rho * wx + d3 * wy) * inv_r2
        s1 = (sgn * rho * wy - d3 * wx) * inv_r2
        if sing1.any():
            t1 = np.where(sing1, o[0] + (0.0 if sgn > 0 else PI), t1)
            c1, s1 = np.where(sing1, np.cos(t1), c1), np.where(sing1, np.sin(t1), s1)
        shoulders.append((c1, s1, *fit(t1 - o[0], 0)))
    # Elbow: θ3 = atan2(a3, d4) − atan2(k, ±root), likewise.
    k = (r2 + wz * wz - a2 * a2 - a3 * a3 - d3 * d3 - d4 * d4) / (2.0 * a2)
    fore2 = a3 * a3 + d4 * d4
    root2 = fore2 - k * k
    reachable = (root2 >= -1e-10) & (rho2 >= -1e-12) & np.isfinite(wx + wy + wz)
    root = np.sqrt(np.maximum(root2, 0.0))
    base3 = math.atan2(a3, d4)
    elbows = []
    for sgn in (1.0, -1.0):
        t3 = base3 - np.arctan2(k, sgn * root)
        c3 = (d4 * sgn * root + a3 * k) / fore2
        s3 = (a3 * sgn * root - d4 * k) / fore2
        elbows.append((t3, c3, s3, *fit(t3 - o[2], 2)))

    q = np.empty((8, 6, n))
    valid = np.empty((8, n), dtype=bool)
    a10, a11, a12 = -r20, -r22, r21
    for ib, (c1, s1, q1, ok1) in enumerate(shoulders):
        u = c1 * wx + s1 * wy
        a00, a01, a02 = c1 * r00 + s1 * r10, c1 * r02 + s1 * r12, -(c1 * r01 + s1 * r11)
        a21 = c1 * r12 - s1 * r02
        for ie, (t3, c3, s3, q3, ok3) in enumerate(elbows):
            y = (-a3 - a2 * c3) * wz - u * (d4 - a2 * s3)
            x = (a2 * s3 - d4) * wz + (a3 + a2 * c3) * u
            t23 = np.arctan2(y, x)
            h = np.hypot(x, y)
            h = np.where(h > 0.0, h, 1.0)
            c23, s23 = x / h, y / h
            q2, ok2 = fit(t23 - t3 - o[1], 1)
            m10 = c23 * a10 - s23 * a00
            m11 = c23 * a11 - s23 * a01
            m12 = c23 * a12 - s23 * a02
            sb = np.hypot(m10, m12)
            t5 = np.arctan2(sb, m11)
            t4 = np.arctan2(a21, -(c23 * a01 + s23 * a11))
            t6 = np.arctan2(m12, m10)
            wsing = sb <= _SING
            if wsing.any():
                m00 = c23 * a00 + s23 * a10
                m02 = c23 * a02 + s23 * a12
                up = m11 > 0.0
                t4 = np.where(wsing, o[3], t4)
                t5 = np.where(wsing, np.where(up, 0.0, PI), t5)
                t6 = np.where(wsing, np.where(up, np.arctan2(m02, m00) - o[3], np.arctan2(-m02, -m00) + o[3]), t6)
            arm_ok = ok1 & ok2 & ok3 & reachable
            for iw in (0, 1):
                b = ib | (ie << 1) | (iw << 2)
                flip = PI if iw else 0.0
                q4, ok4 = fit(t4 + flip - o[3], 3)
                q5, ok5 = fit((-t5 if iw else t5) - o[4], 4)
                q6, ok6 = fit(t6 + flip - o[5], 5)
                q[b] = (q1, q2, q3, q4, q5, q6)
                valid[b] = arm_ok & ok4 & ok5 & ok6
    return q.transpose(2, 0, 1), valid.T, reachable
