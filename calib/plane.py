"""The belt plane in base coordinates, from a board laid flat on the belt and seen by the calibrated camera.

Every corner of every view goes to the base frame through the camera (solvePnP, then the hand–eye); the
board's thickness is taken off along the plane's normal; a plane is fitted (least squares, SVD). Its
height at the pick zone is what the localiser's belt plane (layout.belt.height) should be.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from app.calibration import CameraInfo
from app.files import write_atomic
from calib.board import Board
from calib.handeye import pose_of
from calib.intrinsics import CalibrationFailed, View


@dataclass(frozen=True)
class Plane:
    normal: np.ndarray  # unit, z up
    point: np.ndarray  # on the plane, above the pick zone's centre
    rms_m: float  # corners' distance from the plane

    @property
    def tilt_deg(self) -> float:
        return math.degrees(math.acos(min(1.0, float(self.normal[2]))))


def fit(views: list[View], board: Board, cam: CameraInfo, T_base_camera: np.ndarray, thickness: float,
        pick_xy: np.ndarray) -> Plane:
    if not views:
        raise CalibrationFailed("the board was found in no image: lay it flat on the belt, whole in the image")
    pts = []
    for v in views:
        T = T_base_camera @ pose_of(board, v.detection, cam)
        pts.append(v.detection.object_points @ T[:3, :3].T + T[:3, 3])
    p = np.concatenate(pts)
    c = p.mean(axis=0)
    n = np.linalg.svd(p - c)[2][2]
    n = n if n[2] > 0 else -n
    rms = float(np.sqrt(np.mean(((p - c) @ n) ** 2)))
    c = c - thickness * n
    # The point above the pick zone's centre: c + s·n … moved along the plane to (x, y).
    x, y = pick_xy
    z = c[2] - (n[0] * (x - c[0]) + n[1] * (y - c[1])) / n[2]
    return Plane(n, np.array([x, y, z]), rms)


def save(path: Path, plane: Plane, note: str = "") -> None:
    data = {"frame": "base", "normal": [float(v) for v in plane.normal], "point": [float(v) for v in plane.point],
            "height_m": float(plane.point[2]), "tilt_deg": plane.tilt_deg, "rms_m": plane.rms_m}
    write_atomic(path, (f"# {note}\n" if note else "") + yaml.safe_dump(data, sort_keys=False))
