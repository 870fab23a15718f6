"""The cell's standard motion: from gripping a cutting on the belt to sticking it into a tray cell."""

from __future__ import annotations

import numpy as np

from app import layout
from app.config import CellConfig
from app.kinematics import ik
from app.kinematics.model import ArmModel

LIFT = 0.06  # m: up from the belt after the grasp, and above the cell before the insertion
STANDARD_CELL = 13  # row 1, column 5: a cell in the middle of the tray


def standard_move(cfg: CellConfig, model: ArmModel, cell: int = STANDARD_CELL) -> np.ndarray:
    """Joint waypoints (4, 6): grasp at the pick-zone centre → lift → above the cell → inserted."""
    pick = layout.pick_zone_points(cfg, 1, 1)[0]
    target = layout.tray_cells(cfg)[cell]
    lifted = pick + np.array([0.0, 0.0, LIFT])
    poses = (layout.grasp_pose(0.0, pick), layout.grasp_pose(0.0, lifted),
             layout.insertion_pose(cfg, target, lift=LIFT), layout.insertion_pose(cfg, target))
    q = model.home
    out = []
    for pose in poses:
        q = ik.ik(model, pose, current=q)
        out.append(q)
    return np.array(out)
