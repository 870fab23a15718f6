"""What the arm is: its modified D-H table, joint ranges, limits and tool. Immutable; no per-call state."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from app import transforms
from app.config import CellConfig

# The closed-form IK assumes this structure (Craig's elbow manipulator with a spherical wrist, as the
# SJ603-A): these alphas, a0 = a1 = a4 = a5 = 0, d2 = d5 = 0. Any other table is refused.
_ALPHAS = np.radians([0.0, -90.0, 0.0, -90.0, 90.0, -90.0])


@dataclass(frozen=True)
class ArmModel:
    name: str
    alpha: np.ndarray  # alpha_{i-1}, rad
    a: np.ndarray  # a_{i-1}, m
    d: np.ndarray  # d_i, m
    offset: np.ndarray  # theta_i = q_i + offset_i
    lower: np.ndarray
    upper: np.ndarray
    max_velocity: np.ndarray
    max_acceleration: np.ndarray
    max_jerk: np.ndarray
    max_tcp_speed: float
    weights: np.ndarray
    home: np.ndarray
    T_flange_tool: np.ndarray

    def __post_init__(self) -> None:
        if not np.allclose(self.alpha, _ALPHAS, atol=1e-9):
            raise ValueError("arm.mdh: the closed-form IK needs alphas 0, -90, 0, -90, 90, -90 degrees")
        zero = {"a0": self.a[0], "a1": self.a[1], "a4": self.a[4], "a5": self.a[5],
                "d2": self.d[1], "d5": self.d[4]}
        nonzero = [k for k, v in zero.items() if abs(v) > 1e-12]
        if nonzero:
            raise ValueError(f"arm.mdh: the closed-form IK needs {', '.join(nonzero)} = 0 (spherical wrist)")
        if abs(self.a[2]) < 1e-6:
            raise ValueError("arm.mdh: a2 (upper arm length) must be non-zero")

    @classmethod
    def from_config(cls, cfg: CellConfig) -> ArmModel:
        arm = cfg.arm
        return cls(
            name=arm.name,
            alpha=arm.mdh[:, 0].copy(),
            a=arm.mdh[:, 1].copy(),
            d=arm.mdh[:, 2].copy(),
            offset=arm.mdh[:, 3].copy(),
            lower=arm.joint_min.copy(),
            upper=arm.joint_max.copy(),
            max_velocity=arm.max_velocity.copy(),
            max_acceleration=arm.max_acceleration.copy(),
            max_jerk=arm.max_jerk.copy(),
            max_tcp_speed=arm.max_tcp_speed,
            weights=arm.ik_weights.copy(),
            home=arm.home.copy(),
            T_flange_tool=transforms.make(cfg.tool.xyz, cfg.tool.rpy),
        )

    @property
    def reach(self) -> tuple[float, float]:
        """Nearest and farthest distance of the wrist centre from the shoulder (J2 axis origin)."""
        a2, a3, d3, d4 = self.a[2], self.a[3], self.d[2], self.d[3]
        fore = math.hypot(a3, d4)
        return math.sqrt(max(0.0, (a2 - fore) ** 2 + d3**2)), math.sqrt((a2 + fore) ** 2 + d3**2)

    def within_limits(self, q: np.ndarray, tol: float = 1e-9) -> bool:
        q = np.asarray(q, dtype=float)
        return bool(np.all(q >= self.lower - tol) and np.all(q <= self.upper + tol))


def mdh_transform(alpha: float, a: float, theta: float, d: float) -> np.ndarray:
    """Craig's link transform T_{i-1,i} = RotX(alpha)·TransX(a)·RotZ(theta)·TransZ(d)."""
    ca, sa, ct, st = math.cos(alpha), math.sin(alpha), math.cos(theta), math.sin(theta)
    return np.array([
        [ct, -st, 0.0, a],
        [st * ca, ct * ca, -sa, -sa * d],
        [st * sa, ct * sa, ca, ca * d],
        [0.0, 0.0, 0.0, 1.0],
    ])
