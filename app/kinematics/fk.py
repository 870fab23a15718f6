"""Forward kinematics and the geometric Jacobian of the MD-H chain."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from app.kinematics.model import ArmModel, mdh_transform


def _check_q(q: Sequence[float]) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    if q.shape != (6,):
        raise ValueError(f"expected 6 joint angles, got shape {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError("joint angles must be finite")
    return q


def link_frames(model: ArmModel, q: Sequence[float]) -> list[np.ndarray]:
    """T_base_i for i = 1..6 (frame 6 is the flange)."""
    q = _check_q(q)
    t = np.eye(4)
    out = []
    for i in range(6):
        t = t @ mdh_transform(model.alpha[i], model.a[i], q[i] + model.offset[i], model.d[i])
        out.append(t)
    return out


def fk(model: ArmModel, q: Sequence[float], frame: str = "tool") -> np.ndarray:
    """T_base_tool (or T_base_flange with frame='flange') for joint angles q (rad)."""
    t = link_frames(model, q)[-1]
    if frame == "tool":
        return t @ model.T_flange_tool
    if frame == "flange":
        return t
    raise ValueError(f"frame must be 'tool' or 'flange', got {frame!r}")


def fk_batch(model: ArmModel, q: np.ndarray, frame: str = "tool") -> np.ndarray:
    """Vectorised fk: q (N, 6) → (N, 4, 4)."""
    q = np.asarray(q, dtype=float)
    n = q.shape[0]
    t = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
    for i in range(6):
        ca, sa = np.cos(model.alpha[i]), np.sin(model.alpha[i])
        th = q[:, i] + model.offset[i]
        ct, st = np.cos(th), np.sin(th)
        a, d = model.a[i], model.d[i]
        link = np.zeros((n, 4, 4))
        link[:, 0, 0], link[:, 0, 1], link[:, 0, 3] = ct, -st, a
        link[:, 1, 0], link[:, 1, 1], link[:, 1, 2], link[:, 1, 3] = st * ca, ct * ca, -sa, -sa * d
        link[:, 2, 0], link[:, 2, 1], link[:, 2, 2], link[:, 2, 3] = st * sa, ct * sa, ca, ca * d
        link[:, 3, 3] = 1.0
        t = t @ link
    if frame == "tool":
        return t @ model.T_flange_tool
    if frame == "flange":
        return t
    raise ValueError(f"frame must be 'tool' or 'flange', got {frame!r}")


def jacobian(model: ArmModel, q: Sequence[float], frame: str = "tool") -> np.ndarray:
    """Geometric Jacobian (6×6) in base axes at the tool (or flange) origin: rows vx vy vz wx wy wz."""
    frames = link_frames(model, q)
    end = frames[-1] @ model.T_flange_tool if frame == "tool" else frames[-1]
    if frame not in ("tool", "flange"):
        raise ValueError(f"frame must be 'tool' or 'flange', got {frame!r}")
    p = end[:3, 3]
    jac = np.zeros((6, 6))
    for i, t in enumerate(frames):
        z, o = t[:3, 2], t[:3, 3]
        jac[:3, i] = np.cross(z, p - o)
        jac[3:, i] = z
    return jac


def tool_velocity_batch(model: ArmModel, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
    """Linear velocity of the tool origin, J_v(q)·q̇, for N configurations: (N, 6), (N, 6) → (N, 3).

    Frames are carried as component arrays (R as 9 rows, p as 3) rather than stacked 4×4 products: the
    planners call this in their inner loops, where numpy's per-call cost dominates.
    """
    q = np.asarray(q, dtype=float)
    n = q.shape[0]
    one, zero = np.ones(n), np.zeros(n)
    r = [one, zero, zero, zero, one, zero, zero, zero, one]
    p = [zero, zero, zero]
    frames = []
    for i in range(6):
        ca, sa = float(np.cos(model.alpha[i])), float(np.sin(model.alpha[i]))
        th = q[:, i] + model.offset[i]
        ct, st = np.cos(th), np.sin(th)
        a, d = float(model.a[i]), float(model.d[i])
        # p += R·(a, −sa·d, ca·d); R ← R·RotX(α)·RotZ(θ)
        p = [p[k] + r[3 * k] * a + r[3 * k + 1] * (-sa * d) + r[3 * k + 2] * (ca * d) for k in range(3)]
        cols = []
        for k in range(3):
            r0, r1, r2 = r[3 * k], r[3 * k + 1], r[3 * k + 2]
            y = r1 * ca + r2 * sa  # row k of R·RotX(α): (r0, y, z)
            z = r2 * ca - r1 * sa
            cols.append((r0 * ct + y * st, y * ct - r0 * st, z))
        r = [cols[k][j] for k in range(3) for j in range(3)]
        frames.append((p, (r[2], r[5], r[8])))
    tx, ty, tz = (float(v) for v in model.T_flange_tool[:3, 3])
    pt = [p[k] + r[3 * k] * tx + r[3 * k + 1] * ty + r[3 * k + 2] * tz for k in range(3)]
    vx, vy, vz = zero.copy(), zero.copy(), zero.copy()
    for i, (o, z) in enumerate(frames):
        dx, dy, dz = pt[0] - o[0], pt[1] - o[1], pt[2] - o[2]
        w = qd[:, i]
        vx += (z[1] * dz - z[2] * dy) * w
        vy += (z[2] * dx - z[0] * dz) * w
        vz += (z[0] * dy - z[1] * dx) * w
    return np.stack([vx, vy, vz], axis=1)
