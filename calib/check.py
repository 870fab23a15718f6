"""Is the calibration good enough for the cell? Residuals, the grasp error it predicts, a verdict.

The predicted error is the calibration's own share of the grasp error at the pick zone: a point on the
belt seen at a pixel is put where the calibrated camera says; how far that is from where it is follows
from the uncertainty of the calibration, propagated to first order:
- the intrinsics' covariance (with its correlations), one σ along each of its principal directions, each
  time re-solving the hand–eye (which takes up part of an intrinsics error: the total effect, not the
  partial one);
- the hand–eye pose's covariance from its refinement.
The result is the expected RMS of the 3-D error over a grid of the pick zone.

`verify` is what the cell calls at start: files missing, malformed, made from other intrinsics, or
predicting too large an error are refused with the reason.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from app import calibration, transforms
from app.calibration import CalibrationError, CameraInfo
from calib import handeye

MAX_RMS_PX = 1.0  # intrinsics' reprojection RMS
MAX_HANDEYE_RMS_M = 0.002  # RMS corner residual of the hand–eye samples
MAX_PREDICTED_M = 0.001  # the calibration's share of the paper's 2.3 mm grasp error
INTRINSIC_KEYS = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")


@dataclass(frozen=True)
class Verdict:
    ok: bool
    reasons: list[str] = field(default_factory=list)
    predicted_error_m: float | None = None

    def __bool__(self) -> bool:
        return self.ok

    def line(self) -> str:
        if self.ok:
            tail = f", predicted grasp error from calibration {1e3 * self.predicted_error_m:.2f} mm" \
                if self.predicted_error_m is not None else ""
            return "calibration OK" + tail
        return "calibration refused: " + "; ".join(self.reasons)


def fingerprint(cam: CameraInfo) -> str:
    """A short hash of the intrinsics a hand–eye calibration was made with."""
    text = f"{cam.width} {cam.height} " + " ".join(f"{v:.9g}" for v in [*cam.K.ravel(), *cam.D])
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def on_plane(cam: CameraInfo, T_base_camera: np.ndarray, pixels: np.ndarray, z: float) -> np.ndarray:
    """Base points (N, 3) where the pixels' rays meet the horizontal plane at height z."""
    xy = cam.undistort(pixels)
    rays = np.concatenate([xy, np.ones((len(xy), 1))], axis=1) @ T_base_camera[:3, :3].T
    o = T_base_camera[:3, 3]
    s = (z - o[2]) / rays[:, 2]
    return o + s[:, None] * rays


def pixels_of(cam: CameraInfo, T_base_camera: np.ndarray, points: np.ndarray) -> np.ndarray:
    T = transforms.inverse(T_base_camera)
    return cam.project(points @ T[:3, :3].T + T[:3, 3])


def _with_intrinsics(cam: CameraInfo, delta: np.ndarray) -> CameraInfo:
    """The camera with fx, fy, cx, cy, k1, k2, p1, p2, k3 moved by delta."""
    K, D = cam.K.copy(), cam.D.copy()
    K[0, 0] += delta[0]
    K[1, 1] += delta[1]
    K[0, 2] += delta[2]
    K[1, 2] += delta[3]
    D += delta[4:]
    return replace(cam, K=K, D=D)


def predicted_error(cam: CameraInfo, cam_cov: np.ndarray, samples: list[handeye.Sample],
                    result: handeye.HandEyeResult, points: np.ndarray) -> np.ndarray:
    """Expected RMS 3-D error (m) at each base point (N, 3) on the belt, from the calibration's uncertainty
    (cam_cov: the intrinsics' 9 × 9 covariance)."""
    T_bc, T_tb = result.best.T_base_camera, result.best.T_tool_board
    z = float(points[0, 2])
    px = pixels_of(cam, T_bc, points)
    here = on_plane(cam, T_bc, px, z)
    var = np.zeros(len(points))
    # Along each principal direction of the intrinsics' covariance, one σ: independent contributions.
    w, V = np.linalg.eigh(cam_cov)
    for lam, vec in zip(w, V.T, strict=True):
        if not lam > 0:
            continue
        other = _with_intrinsics(cam, math.sqrt(lam) * vec)
        T_bc2, _, _, _ = handeye.refine(samples, other, T_bc, T_tb)
        d = on_plane(other, T_bc2, px, z) - here
        var += np.sum(d * d, axis=1)
    eps = 1e-6
    J = np.zeros((len(points), 3, 6))
    for k in range(6):
        step = np.zeros(6)
        step[k] = eps
        J[:, :, k] = (on_plane(cam, handeye._local(T_bc, step), px, z) - here) / eps
    var += np.einsum("nik,kl,nil->n", J, result.covariance, J)
    return np.sqrt(var)


def true_error(cam: CameraInfo, T_base_camera: np.ndarray, cam_true: CameraInfo, T_true: np.ndarray,
               points: np.ndarray) -> np.ndarray:
    """Where the calibration puts belt points (N, 3) seen through the true camera, against where they are (m)."""
    px = pixels_of(cam_true, T_true, points)
    return np.linalg.norm(on_plane(cam, T_base_camera, px, float(points[0, 2])) - points, axis=1)


def camera_covariance(data: dict) -> np.ndarray:
    """The intrinsics' 9 × 9 covariance a camera file records; from its standard deviations alone where it
    records no covariance; zeros where it records neither."""
    rec = data.get("calibration") or {}
    cov = rec.get("covariance")
    if isinstance(cov, list) and len(cov) == 81:
        return np.array(cov, dtype=float).reshape(9, 9)
    std = rec.get("std") or {}
    return np.diag([float(std.get(k, 0.0)) ** 2 for k in INTRINSIC_KEYS])


def verify(camera_path: Path | str = calibration.DEFAULT_CAMERA,
           handeye_path: Path | str = calibration.DEFAULT_HANDEYE) -> Verdict:
    """May the cell start with these calibration files? Never raises for a bad file: says why instead."""
    reasons: list[str] = []
    try:
        cam = calibration.load_camera(camera_path)
        he_file = calibration.load_handeye(handeye_path)
    except CalibrationError as e:
        return Verdict(False, [str(e)])
    cam_rec = calibration.read_yaml(camera_path).get("calibration")
    he_rec = calibration.read_yaml(handeye_path).get("calibration")
    if not isinstance(cam_rec, dict) or not isinstance(cam_rec.get("rms_px"), (int, float)):
        reasons.append(f"{camera_path}: no record of a calibration (key 'calibration.rms_px'): "
                       "run python -m calib intrinsics")
    elif isinstance(cam_rec["rms_px"], bool) or not 0 <= cam_rec["rms_px"] <= MAX_RMS_PX:
        reasons.append(f"{camera_path}: reprojection RMS {cam_rec['rms_px']:.2f} px is over {MAX_RMS_PX} px: "
                       "recalibrate the intrinsics with sharper, still views")
    predicted = None
    if not isinstance(he_rec, dict) or not isinstance(he_rec.get("predicted_grasp_error_m"), (int, float)):
        reasons.append(f"{handeye_path}: no record of a calibration (key 'calibration.predicted_grasp_error_m'): "
                       "run python -m calib handeye")
    else:
        predicted = float(he_rec["predicted_grasp_error_m"])
        if isinstance(he_rec["predicted_grasp_error_m"], bool) or not predicted >= 0:  # an error is never below 0
            reasons.append(f"{handeye_path}: predicted grasp error {he_rec['predicted_grasp_error_m']!r} is not a "
                           "length: rerun python -m calib handeye")
        if he_rec.get("camera") != fingerprint(cam):
            reasons.append(f"{handeye_path}: made with other intrinsics than {camera_path}: "
                           "rerun python -m calib handeye with this camera file")
        if he_file.residual_m is None or not 0 <= he_file.residual_m <= MAX_HANDEYE_RMS_M:
            reasons.append(f"{handeye_path}: sample residual {_mm(he_file.residual_m)} is over "
                           f"{1e3 * MAX_HANDEYE_RMS_M:.1f} mm: check the board is rigid on the gripper, "
                           "redo the samples")
        if not predicted <= MAX_PREDICTED_M:
            reasons.append(f"{handeye_path}: predicted grasp error from calibration {1e3 * predicted:.2f} mm is over "
                           f"{1e3 * MAX_PREDICTED_M:.1f} mm: take more samples with more varied rotations")
    return Verdict(not reasons, reasons, predicted)


def _mm(v: float | None) -> str:
    return "missing" if v is None else f"{1e3 * v:.2f} mm"


def sample_lines(samples: list[handeye.Sample], res: handeye.Residuals) -> list[str]:
    lines = [f"{'sample':<16} {'corners':>7} {'pos mm':>8} {'rot deg':>8} {'reproj px':>9}"]
    for s, p, r, x in zip(samples, res.position_m, res.rotation_rad, res.reprojection_px, strict=True):
        lines.append(f"{s.name:<16} {len(s.detection.ids):7d} {1e3 * p:8.3f} {math.degrees(r):8.4f} {x:9.3f}")
    return lines
