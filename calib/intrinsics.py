"""Camera intrinsics from views of a board: OpenCV's calibrateCamera, per-view reprojection errors, the
worst views rejected and the solve rerun, and a check that the views cover the image and tilt the board
(without both, focal length, principal point and distortion cannot be told apart)."""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import yaml

from app.calibration import CameraInfo
from app.files import write_image
from calib.board import Board, Detection

MIN_VIEWS = 6
GRID = (8, 6)  # image cells of the coverage check
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


class CalibrationFailed(Exception):
    """The calibration cannot be made from this input; the message says what to do."""


def read_yaml(path: Path, missing: str) -> object:
    """A calibration input's YAML document; CalibrationFailed naming the file and the fault (missing says
    what the file should hold)."""
    try:
        return yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise CalibrationFailed(f"{path}: not readable ({e.strerror}): {missing}") from None
    except UnicodeDecodeError as e:
        raise CalibrationFailed(f"{path}: not UTF-8 text (byte {e.start} is not); save it as UTF-8") from None
    except RecursionError:
        raise CalibrationFailed(f"{path}: nested deeper than a calibration input is") from None
    except yaml.YAMLError as e:
        raise CalibrationFailed(f"{path}: not valid YAML ({str(e).splitlines()[0]})") from None


@dataclass(frozen=True)
class View:
    name: str
    detection: Detection


@dataclass(frozen=True)
class ViewError:
    name: str
    corners: int
    rms_px: float
    rejected: bool


@dataclass(frozen=True)
class Coverage:
    cells: float  # fraction of the GRID cells holding at least one corner
    max_tilt_deg: float  # largest angle between the board normal and the optical axis
    tilt_x_deg: float  # largest tilt about the image x axis (board turned up/down)
    tilt_y_deg: float  # … about the image y axis (turned left/right)
    problems: tuple[str, ...]


@dataclass(frozen=True)
class Intrinsics:
    camera: CameraInfo
    rms_px: float
    std: np.ndarray  # 1-σ of fx, fy, cx, cy, k1, k2, p1, p2, k3
    covariance: np.ndarray  # 9 × 9 of the same (zero rows and columns for a parameter held fixed)
    views: list[ViewError]
    coverage: Coverage
    rvecs: list[np.ndarray] = field(repr=False, default_factory=list)

    def summary(self) -> dict:
        """What the camera file records about how good the calibration is."""
        return {"rms_px": self.rms_px, "views": sum(not v.rejected for v in self.views),
                "rejected_views": [v.name for v in self.views if v.rejected],
                "std": {k: float(s) for k, s in zip(("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"),
                                                     self.std, strict=True)},
                "covariance": [float(v) for v in self.covariance.ravel()],
                "coverage": {"cells": self.coverage.cells, "max_tilt_deg": self.coverage.max_tilt_deg,
                             "problems": list(self.coverage.problems)}}


def load_views(folder: Path, board: Board, progress: bool = True) -> tuple[list[View], tuple[int, int], list[str]]:
    """Detect the board in every image of a folder: the views it was found in, the image size (w, h), and
    the names of the images it was not found in."""
    if not folder.is_dir():
        raise CalibrationFailed(f"{folder}: not a folder of images")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise CalibrationFailed(f"{folder}: no images ({', '.join(IMAGE_SUFFIXES)}) in it")
    views, missing, size = [], [], None
    for i, p in enumerate(files, 1):
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise CalibrationFailed(f"{p}: not a readable image")
        if size is None:
            size = (img.shape[1], img.shape[0])
        elif size != (img.shape[1], img.shape[0]):
            raise CalibrationFailed(f"{p}: {img.shape[1]}x{img.shape[0]} px, the others are {size[0]}x{size[1]}: "
                                    "every view must come from the same camera at the same resolution")
        det = board.detect(img)
        if progress:
            sys.stderr.write(f"\rdetecting {i}/{len(files)} {p.name}: "
                             f"{'no board' if det is None else f'{len(det.ids)} corners'}   ")
        if det is None:
            missing.append(p.name)
        else:
            views.append(View(p.name, det))
    if progress:
        sys.stderr.write("\n")
    return views, size, missing


def calibrate(views: list[View], size: tuple[int, int], name: str = "camera", fix_k3: bool = True,
              reject_factor: float = 3.0, min_views: int = MIN_VIEWS) -> Intrinsics:
    """Intrinsics of one camera from its views; views whose error is far above the others are dropped and
    the solve is rerun (while enough remain)."""
    if len(views) < min_views:
        raise CalibrationFailed(f"the board was found in {len(views)} view(s), at least {min_views} are needed: "
                                "take more views (board still, whole board in the image, tilted 20-45° "
                                "in different directions, covering the image's corners)")
    kept = list(range(len(views)))
    rejected: set[int] = set()
    flags = cv2.CALIB_FIX_K3 if fix_k3 else 0
    while True:
        rms, K, D, rvecs, tvecs, per_view = _solve([views[i] for i in kept], size, flags)
        med = float(np.median(per_view))
        worst = int(np.argmax(per_view))
        # Only a view clearly apart from the rest is dropped, one at a time, and never below the minimum.
        if per_view[worst] > max(reject_factor * med, 0.3) and len(kept) > min_views:
            rejected.add(kept.pop(worst))
            continue
        break
    cam = CameraInfo(size[0], size[1], K, D.ravel()[:5], name)
    errors = []
    pv = dict(zip(kept, per_view, strict=True))
    for i, v in enumerate(views):
        if i in rejected:
            err = _view_error(v, cam, size)
            errors.append(ViewError(v.name, len(v.detection.ids), err, True))
        else:
            errors.append(ViewError(v.name, len(v.detection.ids), float(pv[i]), False))
    cov = covariance([views[i] for i in kept], cam, rvecs, tvecs, fix_k3)
    used = coverage([views[i] for i in kept], rvecs, size)
    return Intrinsics(cam, float(rms), np.sqrt(np.diag(cov)), cov, errors, used, [np.asarray(r).ravel() for r in rvecs])


def _solve(views: list[View], size: tuple[int, int], flags: int):
    obj = [v.detection.object_points.astype(np.float32) for v in views]
    img = [v.detection.pixels.astype(np.float32).reshape(-1, 1, 2) for v in views]
    w, h = size
    K0 = np.array([[max(w, h), 0, w / 2], [0, max(w, h), h / 2], [0, 0, 1]], dtype=np.float64)
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    rms, K, D, rvecs, tvecs, _, _, per_view = cv2.calibrateCameraExtended(
        obj, img, size, K0, np.zeros(5), flags=flags, criteria=crit)
    return rms, K, np.asarray(D).ravel()[:5], rvecs, tvecs, np.asarray(per_view).ravel()


def covariance(views: list[View], cam: CameraInfo, rvecs, tvecs, fix_k3: bool) -> np.ndarray:
    """The intrinsics' full 9 × 9 covariance (fx, fy, cx, cy, k1, k2, p1, p2, k3), from the Jacobian of every
    corner's reprojection over the intrinsics and every view's pose, the views' poses marginalised out.
    OpenCV gives only the standard deviations; the correlations (fx with fy above all) decide how much of
    an intrinsics error the hand–eye takes up, so the check needs them."""
    n_in = 8 if fix_k3 else 9
    n = n_in + 6 * len(views)
    JtJ, r2, m = np.zeros((n, n)), 0.0, 0
    for i, v in enumerate(views):
        proj, jac = cv2.projectPoints(v.detection.object_points, rvecs[i], tvecs[i], cam.K, cam.D)
        r = proj.reshape(-1, 2) - v.detection.pixels
        r2, m = r2 + float(np.sum(r * r)), m + r.size
        J = np.zeros((jac.shape[0], n))
        J[:, :n_in] = jac[:, 6:6 + n_in]
        J[:, n_in + 6 * i:n_in + 6 * i + 6] = jac[:, :6]
        JtJ += J.T @ J
    sigma2 = r2 / max(m - n, 1)
    full = np.linalg.inv(JtJ) * sigma2
    out = np.zeros((9, 9))
    out[:n_in, :n_in] = full[:n_in, :n_in]
    return out


def _view_error(v: View, cam: CameraInfo, size: tuple[int, int]) -> float:
    ok, rvec, tvec = cv2.solvePnP(v.detection.object_points, v.detection.pixels, cam.K, cam.D)
    proj, _ = cv2.projectPoints(v.detection.object_points, rvec, tvec, cam.K, cam.D)
    return float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - v.detection.pixels) ** 2, axis=1))))


def coverage(views: list[View], rvecs, size: tuple[int, int]) -> Coverage:
    w, h = size
    gx, gy = GRID
    hit = np.zeros((gy, gx), bool)
    for v in views:
        px = v.detection.pixels
        cx = np.clip((px[:, 0] / w * gx).astype(int), 0, gx - 1)
        cy = np.clip((px[:, 1] / h * gy).astype(int), 0, gy - 1)
        hit[cy, cx] = True
    normals = np.array([cv2.Rodrigues(np.asarray(r, dtype=np.float64))[0][:, 2] for r in rvecs])
    tilt = np.degrees(np.arccos(np.clip(normals[:, 2], -1, 1)))
    tilt_x = np.degrees(np.arcsin(np.clip(np.abs(normals[:, 1]), 0, 1)))
    tilt_y = np.degrees(np.arcsin(np.clip(np.abs(normals[:, 0]), 0, 1)))
    problems = []
    corners = [hit[0, 0], hit[0, -1], hit[-1, 0], hit[-1, -1]]
    if hit.mean() < 0.6:
        problems.append(f"the board covered {100 * hit.mean():.0f} % of the image (want 60 % or more): "
                        "add views with the board near the edges")
    if sum(corners) < 3:
        problems.append(f"only {sum(corners)} of the image's 4 corners saw the board: add views with the board "
                        "in the image's corners (that is where the distortion is)")
    if tilt_x.max() < 15 or tilt_y.max() < 15:
        problems.append(f"the board was tilted at most {tilt_x.max():.0f}° up/down and {tilt_y.max():.0f}° "
                        "left/right (want 15° or more both ways): add tilted views")
    return Coverage(float(hit.mean()), float(tilt.max()), float(tilt_x.max()), float(tilt_y.max()), tuple(problems))


def picture(path: Path, views: list[View], result: Intrinsics, example: np.ndarray | None) -> None:
    """One image: every corner used (green) or rejected (red) over the coverage grid, beside one view
    with its detected corners drawn."""
    w, h = result.camera.width, result.camera.height
    canvas = np.full((h, w, 3), 40, np.uint8)
    gx, gy = GRID
    for i in range(1, gx):
        cv2.line(canvas, (int(i * w / gx), 0), (int(i * w / gx), h), (90, 90, 90), 1)
    for j in range(1, gy):
        cv2.line(canvas, (0, int(j * h / gy)), (w, int(j * h / gy)), (90, 90, 90), 1)
    rejected = {v.name for v in result.views if v.rejected}
    for v in views:
        colour = (0, 0, 255) if v.name in rejected else (0, 220, 0)
        for p in v.detection.pixels:
            cv2.circle(canvas, (int(round(p[0])), int(round(p[1]))), 2, colour, -1)
    cv2.putText(canvas, f"RMS {result.rms_px:.3f} px, coverage {100 * result.coverage.cells:.0f} %, "
                f"max tilt {result.coverage.max_tilt_deg:.0f} deg", (10, 30), cv2.FONT_HERSHEY_SIMPLEX,
                max(w / 1600, 0.5), (255, 255, 255), 1, cv2.LINE_AA)
    panels = [canvas]
    if example is not None:
        ex = cv2.cvtColor(example, cv2.COLOR_GRAY2BGR) if example.ndim == 2 else example.copy()
        for p in views[0].detection.pixels:
            cv2.circle(ex, (int(round(p[0])), int(round(p[1]))), max(3, w // 300), (0, 0, 255), 1, cv2.LINE_AA)
        panels.append(ex)
    write_image(path, np.hstack(panels))

