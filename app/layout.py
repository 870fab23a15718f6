"""Where things are in the cell: tray cells, the belt pick zone, and the tool poses that grasp and stick.

Tool frame (see cell.toml): z is the approach direction out of the jaws; the held stem lies along y with
its cut end towards −y.
"""

from __future__ import annotations

import math

import numpy as np

from app import transforms
from app.config import CellConfig


def tray_cells(cfg: CellConfig) -> np.ndarray:
    """Centres of the tray's cells on its surface, in base coordinates, (rows·cols, 3), row-major."""
    t = cfg.tray
    rows, cols = np.meshgrid(np.arange(t.rows), np.arange(t.cols), indexing="ij")
    local = np.stack([rows.ravel() * t.pitch, cols.ravel() * t.pitch, np.zeros(rows.size)], axis=1)
    return local @ transforms.rot_z(t.yaw).T + t.origin


def grasp_pose(yaw: float, xyz: np.ndarray) -> np.ndarray:
    """T_base_tool gripping a cutting lying at `xyz` (its petiole) whose cut end points along `yaw`.

    The jaws come straight down (tool z = −z_base); the stem lies along tool −y.
    """
    return transforms.make(xyz, (math.pi, 0.0, yaw - math.pi / 2))


def insertion_pose(cfg: CellConfig, cell_xyz: np.ndarray, inclination: float | None = None,
                   lift: float = 0.0, turn: float = 0.0) -> np.ndarray:
    """T_base_tool where the arm stops to stick a cutting: with the push cylinder extended by its stroke the cut
    end goes `depth` below the surface at the cell centre, the stem at `inclination` to the surface (default
    from the config), the cut end towards the arm; `lift` backs the tool off further along the stem (the
    pre-insertion pose).

    The tool approaches horizontally, pointing away from the arm's base, so the wrist trails behind the
    cutting and the tray stays clear of the forearm; `turn` (rad) swings that direction, and with it the
    lean, about the vertical through the cell centre. Upright, the cutting then turns about its own stem,
    which the tray does not mind, and the wrist comes less far round from the belt.
    """
    ins = cfg.insertion
    alpha = ins.inclination if inclination is None else inclination
    radial = np.array([cell_xyz[0], cell_xyz[1], 0.0])
    norm = np.linalg.norm(radial)
    radial = transforms.rot_z(turn) @ (radial / norm if norm > 1e-9 else np.array([1.0, 0.0, 0.0]))
    tangential = np.cross([0.0, 0.0, 1.0], radial)
    # Upright: y up (stem hangs along −y), z radial out; then lean by (90° − α) about the tangential axis.
    upright = np.column_stack([tangential, [0.0, 0.0, 1.0], radial])
    lean = math.pi / 2 - alpha
    r = upright @ transforms.rot_x(lean)
    down = -r[:, 1]  # along the stem towards the cut end
    stem_end = np.asarray(cell_xyz, dtype=float) + down * (ins.depth / math.sin(alpha))
    out = np.eye(4)
    out[:3, :3] = r
    out[:3, 3] = stem_end - down * (ins.grip_to_stem_end + ins.push_stroke + lift)
    return out


def pick_zone_points(cfg: CellConfig, nx: int = 3, ny: int = 3) -> np.ndarray:
    """A grid over the belt's pick zone at the belt surface, (nx·ny, 3)."""
    b = cfg.belt
    xs, ys = np.meshgrid(np.linspace(*b.pick_x, nx), np.linspace(*b.pick_y, ny), indexing="ij")
    return np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, b.height)], axis=1)
