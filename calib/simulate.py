"""The twin's calibration, made the way a technician makes the real one: the renderer draws views of a
printed board through the twin's TRUE camera (app.sim.truth), and the same code as on the line turns
them into calibration files. So the files the twin's cell runs with carry a real calibration error.

- intrinsics: a board held by hand at 0.35–0.7 m, tilted up to 45° about varied axes, over the whole image;
- hand–eye: the --auto pose set on the simulated arm (FK of each pose's joints), the board on its bracket
  as built (truth), not as drawn.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from app import transforms
from app.calibration import CameraInfo
from app.perception.frame import Frame
from app.sim import truth
from app.sim.board import BoardRenderer, Look
from calib.board import Board


def hand_held_poses(cam: CameraInfo, board: Board, n: int, rng: np.random.Generator) -> list[np.ndarray]:
    """n board poses T_camera_board with the whole board in view, spread over the image and its corners,
    at varied distances and tilts."""
    obj = board.all_object_points()
    centre = obj.mean(axis=0)
    out: list[np.ndarray] = []
    golden = math.pi * (3 - math.sqrt(5))
    while len(out) < n:
        k = len(out)
        # Every other view aims at an image corner region, the rest anywhere.
        if k % 2 == 0:
            u = rng.choice([0.18, 0.82]) + rng.uniform(-0.06, 0.06)
            v = rng.choice([0.2, 0.8]) + rng.uniform(-0.06, 0.06)
        else:
            u, v = rng.uniform(0.25, 0.75, 2)
        ray = np.append(cam.undistort(np.array([[u * cam.width, v * cam.height]]))[0], 1.0)
        axis = np.array([math.cos(k * golden), math.sin(k * golden), 0.0])
        R = Rotation.from_rotvec(axis * math.radians(rng.uniform(10, 45))).as_matrix() @ \
            transforms.rot_z(math.radians(rng.uniform(-30, 30)))
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = ray / np.linalg.norm(ray) * rng.uniform(0.35, 0.7) - R @ centre
        cam_pts = obj @ R.T + T[:3, 3]
        px = cam.project(cam_pts)
        if cam_pts[:, 2].min() > 0.1 and px.min() > 4 and px[:, 0].max() < cam.width - 4 \
                and px[:, 1].max() < cam.height - 4:
            out.append(T)
    return out


def write_views(folder: Path, cam: CameraInfo, board: Board, n: int, seed: int) -> None:
    """n hand-held views of the board through camera `cam`, as PNG files."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    rend = BoardRenderer(cam, board, seed=seed)
    for i, T in enumerate(hand_held_poses(cam, board, n, rng)):
        cv2.imwrite(str(folder / f"view{i:03d}.png"), rend.render(T, rng, Look.random(rng)))


class SimArm:
    """The twin's arm for calibration: it is where it is told to be, and reports its joints."""

    def __init__(self, q: np.ndarray) -> None:
        self.q = np.array(q, dtype=float)

    def move_to(self, q: np.ndarray) -> None:
        self.q = np.array(q, dtype=float)

    def joints(self) -> np.ndarray:
        return self.q.copy()


class SimBoardCamera:
    """The twin's true camera looking at the board on the simulated arm's bracket, as a FrameSource."""

    def __init__(self, arm: SimArm, fk_of, board: Board, seed: int = 0,
                 camera: CameraInfo = truth.CAMERA, T_base_camera: np.ndarray = truth.T_BASE_CAMERA,
                 T_tool_board: np.ndarray = truth.T_TOOL_BOARD) -> None:
        self.arm, self.fk_of, self.camera = arm, fk_of, camera
        self.T_camera_base = transforms.inverse(T_base_camera)
        self.T_tool_board = T_tool_board
        self.renderer = BoardRenderer(camera, board, seed=seed)
        self.rng = np.random.default_rng(seed)
        self._seq = 0

    def read(self, timeout: float = 1.0) -> Frame:
        T = self.T_camera_base @ self.fk_of(self.arm.q) @ self.T_tool_board
        grey = self.renderer.render(T, self.rng, Look.random(self.rng))
        self._seq += 1
        return Frame(cv2.cvtColor(grey, cv2.COLOR_GRAY2RGB), np.zeros(grey.shape, np.uint16), 0.0, self._seq)

    def close(self) -> None:
        pass
