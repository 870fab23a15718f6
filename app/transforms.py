"""Rigid transforms as 4×4 numpy arrays. T_a_b maps points in frame b to frame a.

Orientation triples (rx, ry, rz) mean R = Rz(rz)·Ry(ry)·Rx(rx), as the paper's poses.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rpy_to_matrix(rpy: Sequence[float]) -> np.ndarray:
    """R = Rz(rz)·Ry(ry)·Rx(rx)."""
    rx, ry, rz = rpy
    return rot_z(rz) @ rot_y(ry) @ rot_x(rx)


def matrix_to_rpy(r: np.ndarray) -> np.ndarray:
    """Inverse of rpy_to_matrix; at ry = ±π/2 (gimbal lock) rx is set to 0."""
    sy = -r[2, 0]
    if abs(sy) > 1.0 - 1e-12:
        ry = math.copysign(math.pi / 2, sy)
        return np.array([0.0, ry, math.atan2(-r[0, 1], r[1, 1])])
    return np.array([math.atan2(r[2, 1], r[2, 2]), math.asin(sy), math.atan2(r[1, 0], r[0, 0])])


def make(xyz: Sequence[float], rpy: Sequence[float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """T from a translation and an (rx, ry, rz) orientation."""
    t = np.eye(4)
    t[:3, :3] = rpy_to_matrix(rpy)
    t[:3, 3] = xyz
    return t


def inverse(t: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    r = t[:3, :3]
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ t[:3, 3]
    return out


def rotation_angle(r: np.ndarray) -> float:
    """Angle (rad) of a rotation matrix, robust near 0 and π."""
    c = (np.trace(r) - 1.0) / 2.0
    s = np.linalg.norm([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / 2.0
    return math.atan2(s, c)
