"""The tray's frame from reference points: cell centres touched with the tool tip (joints → FK), or seen
in the image (pixel → the tray surface's plane through the calibrated camera).

The nominal grid (rows along the tray's x, columns along its y, `pitch` apart) is fitted to the measured
centres by a rigid motion in the plane (Kabsch): the origin (cell 0, 0) and yaw that layout.tray takes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from app.files import write_atomic
from calib.intrinsics import CalibrationFailed, read_yaml


@dataclass(frozen=True)
class TrayFrame:
    origin: np.ndarray  # base xyz of cell (0, 0)'s centre on the tray surface
    yaw: float  # rad about base z
    residuals_m: np.ndarray  # per reference point, in the plane


def read_points(path: Path) -> tuple[str, list[tuple[tuple[int, int], list[float]]]]:
    """('touched', [(cell, q)]) or ('seen', [(cell, pixel)]) from a reference-points file."""
    data = read_yaml(path, "a tray reference-points file (touched: or seen:)")
    kinds = [k for k in ("touched", "seen") if isinstance(data, dict) and k in data]
    if len(kinds) != 1:
        raise CalibrationFailed(f"{path}: expected one key, 'touched' (cell + q per point) or 'seen' (cell + pixel)")
    kind = kinds[0]
    value_key, n = ("q", 6) if kind == "touched" else ("pixel", 2)
    out = []
    for i, p in enumerate(data[kind] or []):
        cell, val = (p.get("cell"), p.get(value_key)) if isinstance(p, dict) else (None, None)
        if not (isinstance(cell, list) and len(cell) == 2 and all(isinstance(c, int) for c in cell)
                and isinstance(val, list) and len(val) == n
                and all(isinstance(v, (int, float)) and math.isfinite(v) for v in val)):
            raise CalibrationFailed(f"{path}: key '{kind}[{i}]': expected {{cell: [row, col], {value_key}: "
                                    f"[{n} numbers]}}")
        out.append(((cell[0], cell[1]), [float(v) for v in val]))
    return kind, out


def fit(cells: list[tuple[int, int]], measured: np.ndarray, pitch: float) -> TrayFrame:
    """The frame whose grid best matches the measured centres (N, 3)."""
    if len(cells) < 2:
        raise CalibrationFailed(f"{len(cells)} reference point(s): at least 2 cells (3 far apart are better, "
                                "e.g. two corners of the tray and the far one)")
    local = np.array([[r * pitch, c * pitch] for r, c in cells], dtype=float)
    if np.ptp(local, axis=0).max() < pitch:
        raise CalibrationFailed("the reference points are all one cell: use cells far apart on the tray")
    m = np.asarray(measured, dtype=float)
    lc, mc = local.mean(axis=0), m[:, :2].mean(axis=0)
    H = (local - lc).T @ (m[:, :2] - mc)
    U, _, Vt = np.linalg.svd(H)
    R = Vt.T @ U.T
    if np.linalg.det(R) < 0:  # a mirrored fit means the cells were numbered the other way round
        raise CalibrationFailed("the reference points are mirrored against the grid: check the rows and "
                                "columns of the cells named (rows run along the tray's x)")
    t = mc - R @ lc
    res = np.linalg.norm(local @ R.T + t - m[:, :2], axis=1)
    yaw = math.atan2(R[1, 0], R[0, 0])
    return TrayFrame(np.array([t[0], t[1], float(m[:, 2].mean())]), yaw, res)


def save(path: Path, tray: TrayFrame, note: str = "") -> None:
    data = {"frame": "base", "origin": [float(v) for v in tray.origin], "yaw": float(tray.yaw),
            "residuals_m": [float(v) for v in tray.residuals_m]}
    write_atomic(path, (f"# {note}\n" if note else "") + yaml.safe_dump(data, sort_keys=False))
