"""Calibration files the cell reads: camera intrinsics (ROS camera_info YAML) and the eye-to-hand
extrinsic (YAML: translation + quaternion of the camera in the base frame).

A missing or malformed file fails with the file, the key and what was expected (CalibrationError).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from app.errors import CellError
from app.files import write_atomic

CALIB_DIR = Path(__file__).resolve().parents[1] / "calib"
DEFAULT_CAMERA = CALIB_DIR / "camera.yaml"
DEFAULT_HANDEYE = CALIB_DIR / "handeye.yaml"


class CalibrationError(CellError, ValueError):
    def __init__(self, path: Path | str, key: str, expected: str) -> None:
        self.path, self.key = str(path), key
        super().__init__(f"{path}: key '{key}': expected {expected}")


@dataclass(frozen=True)
class CameraInfo:
    """Pinhole + plumb_bob (OpenCV k1 k2 p1 p2 k3) intrinsics of one image size."""

    width: int
    height: int
    K: np.ndarray  # (3, 3)
    D: np.ndarray  # (5,)
    name: str = "letmc520"

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Camera-frame points (N, 3) → distorted pixel coordinates (N, 2)."""
        p = np.asarray(points_cam, dtype=float)
        x, y = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
        k1, k2, p1, p2, k3 = self.D
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.stack([self.K[0, 0] * xd + self.K[0, 2], self.K[1, 1] * yd + self.K[1, 2]], axis=1)

    def undistort(self, pixels: np.ndarray) -> np.ndarray:
        """Distorted pixels (N, 2) → normalised image coordinates (N, 2) (x/z, y/z)."""
        import cv2

        pts = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
        return cv2.undistortPoints(pts, self.K, self.D).reshape(-1, 2)


@dataclass(frozen=True)
class HandEye:
    """T_base_camera: maps camera-frame points to the base frame."""

    T_base_camera: np.ndarray
    residual_m: float | None = None
    residual_rad: float | None = None


def read_yaml(path: Path | str) -> dict[str, Any]:
    """A calibration file's top-level mapping (CalibrationError if it is missing or not YAML)."""
    p = Path(path)
    try:
        data = yaml.safe_load(p.read_text(encoding="utf-8"))
    except OSError as e:
        raise CalibrationError(p, "<file>", f"a readable YAML file ({e.strerror})") from None
    except UnicodeDecodeError as e:
        raise CalibrationError(p, "<file>", f"UTF-8 text (byte {e.start} is not)") from None
    except RecursionError:
        raise CalibrationError(p, "<file>", "YAML nested no deeper than a calibration file is") from None
    except yaml.YAMLError as e:
        raise CalibrationError(p, "<file>", f"valid YAML ({str(e).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise CalibrationError(p, "<file>", "a mapping at the top level")
    return data


def _numbers(path: Path | str, data: dict[str, Any], key: str, n: int) -> np.ndarray:
    node = data
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            raise CalibrationError(path, key, f"{n} numbers (missing)")
        node = node[part]
    vals = node if isinstance(node, list) else None
    if vals is None or len(vals) != n or not all(
        isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in vals
    ):
        raise CalibrationError(path, key, f"a list of {n} finite numbers")
    return np.array(vals, dtype=float)


def load_camera(path: Path | str = DEFAULT_CAMERA) -> CameraInfo:
    d = read_yaml(path)
    for key in ("image_width", "image_height"):
        if not isinstance(d.get(key), int) or d[key] <= 0:
            raise CalibrationError(path, key, "a positive integer")
    model = d.get("distortion_model", "plumb_bob")
    if model != "plumb_bob":
        raise CalibrationError(path, "distortion_model", "'plumb_bob'")
    K = _numbers(path, d, "camera_matrix.data", 9).reshape(3, 3)
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise CalibrationError(path, "camera_matrix.data", "positive focal lengths")
    D = _numbers(path, d, "distortion_coefficients.data", 5)
    return CameraInfo(int(d["image_width"]), int(d["image_height"]), K, D, str(d.get("camera_name", "camera")))


def save_camera(path: Path | str, cam: CameraInfo, rms: float | None = None, extra: dict | None = None,
                note: str = "") -> None:
    """Write the ROS camera_info layout; `extra` adds keys after it (how the calibration was made)."""
    P = np.zeros((3, 4))
    P[:, :3] = cam.K
    data = {
        "image_width": cam.width, "image_height": cam.height, "camera_name": cam.name,
        "camera_matrix": {"rows": 3, "cols": 3, "data": [float(x) for x in cam.K.ravel()]},
        "distortion_model": "plumb_bob",
        "distortion_coefficients": {"rows": 1, "cols": 5, "data": [float(x) for x in cam.D]},
        "rectification_matrix": {"rows": 3, "cols": 3, "data": [float(x) for x in np.eye(3).ravel()]},
        "projection_matrix": {"rows": 3, "cols": 4, "data": [float(x) for x in P.ravel()]},
    }
    if rms is not None:
        data["rms_px"] = float(rms)
    data.update(extra or {})
    text = yaml.safe_dump(data, sort_keys=False, default_flow_style=None)
    write_atomic(path, (f"# {note}\n" if note else "") + text)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(x, y, z, w) → rotation matrix."""
    x, y, z, w = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """Rotation matrix → (x, y, z, w) with w ≥ 0."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(r).as_quat()
    return q if q[3] >= 0 else -q


def load_handeye(path: Path | str = DEFAULT_HANDEYE) -> HandEye:
    d = read_yaml(path)
    t = _numbers(path, d, "translation", 3)
    q = _numbers(path, d, "rotation", 4)
    if abs(np.linalg.norm(q) - 1.0) > 1e-3:
        raise CalibrationError(path, "rotation", "a unit quaternion [x, y, z, w]")
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(q)
    T[:3, 3] = t
    res = d.get("residuals", {}) or {}
    return HandEye(T, res.get("translation_m"), res.get("rotation_rad"))


def save_handeye(path: Path | str, he: HandEye, note: str = "", extra: dict | None = None) -> None:
    """Write translation + quaternion; `extra` adds keys after them (how the calibration was made)."""
    data: dict[str, Any] = {
        "parent_frame": "base", "child_frame": "camera",
        "translation": [float(x) for x in he.T_base_camera[:3, 3]],
        "rotation": [float(x) for x in matrix_to_quat(he.T_base_camera[:3, :3])],
    }
    if he.residual_m is not None:
        data["residuals"] = {"translation_m": float(he.residual_m), "rotation_rad": float(he.residual_rad or 0.0)}
    data.update(extra or {})
    text = (f"# {note}\n" if note else "") + yaml.safe_dump(data, sort_keys=False, default_flow_style=None)
    write_atomic(path, text)


