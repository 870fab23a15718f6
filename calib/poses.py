"""The pose set of `handeye --auto`: where the arm holds the board for each sample.

As the hand–eye literature recommends (Tsai & Lenz; Shah): large rotations between samples about axes
spread over all directions, the board well inside the image at its working distance, no pose near a
singularity of the solve (parallel axes). Each pose tilts the board 15–35° out of the image plane about
an axis turned by the golden angle from the last, spins it about its normal, and places it at a pixel
spread over the image and a distance of 0.40–0.55 m. A pose is kept only if the IK reaches it within the
joint ranges, the whole board projects inside the image, and the arm's joints, the tool and the board
stay above the belt with a clearance. The kept poses are ordered so each move is short.
"""

from __future__ import annotations

import math

import numpy as np

from app import transforms
from app.calibration import CameraInfo
from app.config import CellConfig
from app.kinematics import ik
from app.kinematics.fk import fk, link_frames
from app.kinematics.model import ArmModel
from calib.board import Board
from calib.handeye import rotation_axes_problem
from calib.intrinsics import CalibrationFailed

# The bracket the gripper holds the board by, as drawn: the board's first corner 5 cm beside the jaw
# centre, its face up when the tool points down, so the camera sees it past the wrist.
BRACKET = transforms.make([0.05, -0.0625, 0.01])
CLEARANCE = 0.05  # m above the belt for the joints, tool and board
GOLDEN = math.pi * (3 - math.sqrt(5))


def generate(model: ArmModel, cfg: CellConfig, cam: CameraInfo, T_base_camera: np.ndarray, board: Board,
             n: int = 20, T_tool_board: np.ndarray = BRACKET, seed: int = 0,
             attempts: int = 400) -> list[np.ndarray]:
    """n joint states (rad), each holding the board at a pose of the set, in the order to visit them."""
    rng = np.random.default_rng(seed)
    obj = board.all_object_points()
    centre = obj.mean(axis=0)
    board_to_tool = transforms.inverse(T_tool_board)
    floor = cfg.belt.height + CLEARANCE
    q, kept = model.home.copy(), []
    for k in range(attempts):
        if len(kept) == n:
            break
        u = rng.uniform(0.25, 0.75) * cam.width
        v = rng.uniform(0.25, 0.75) * cam.height
        dist = rng.uniform(0.40, 0.55)
        phi = k * GOLDEN
        tilt = math.radians(rng.uniform(15, 35))
        spin = math.radians(rng.uniform(-40, 40))
        ray = np.append(cam.undistort(np.array([[u, v]]))[0], 1.0)
        axis = np.array([math.cos(phi), math.sin(phi), 0.0])
        R = _axis_angle(axis, tilt) @ transforms.rot_z(spin)
        T_cb = np.eye(4)
        T_cb[:3, :3] = R
        T_cb[:3, 3] = ray / np.linalg.norm(ray) * dist - R @ centre
        T_base_tool = T_base_camera @ T_cb @ board_to_tool
        try:
            qk = ik.ik(model, T_base_tool, current=q)
        except (ik.Unreachable, ik.OutOfLimits):
            continue
        px = cam.project(obj @ T_cb[:3, :3].T + T_cb[:3, 3])
        m = 0.04 * cam.width
        if px.min() < m or px[:, 0].max() > cam.width - m or px[:, 1].max() > cam.height - m:
            continue
        T_base_board = T_base_camera @ T_cb
        board_z = (obj @ T_base_board[:3, :3].T + T_base_board[:3, 3])[:, 2]
        joints_z = [T[2, 3] for T in link_frames(model, qk)] + [fk(model, qk)[2, 3]]
        if min(board_z.min(), min(joints_z)) < floor:
            continue
        kept.append(qk)
        q = qk
    if len(kept) < n:
        raise CalibrationFailed(f"only {len(kept)} of {n} board poses are reachable, in view and clear of the belt: "
                                "check the camera pose file and the bracket, or ask for fewer samples")
    order = _short_tour(model, kept)
    problem = rotation_axes_problem([fk(model, kept[i]) for i in order])
    if problem:
        raise CalibrationFailed(f"the generated poses are not usable: {problem}")
    return [kept[i] for i in order]


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix()


def _short_tour(model: ArmModel, qs: list[np.ndarray]) -> list[int]:
    """Nearest-neighbour order from home, by the IK's weighted joint distance."""
    left, order, cur = list(range(len(qs))), [], model.home
    while left:
        i = min(left, key=lambda j: ik.distance(model, qs[j], cur))
        order.append(i)
        left.remove(i)
        cur = qs[i]
    return order
