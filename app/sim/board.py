"""Synthetic views of a calibration board: the printed sheet at a 6-D pose, seen through a camera model.

Every output pixel is the mean of ss × ss sub-pixel rays (anti-aliasing). Each ray is a pixel position
undistorted through the camera's plumb_bob model, so the image carries the lens's distortion exactly;
the ray meets the board plane, and the sheet's texture is read where it does. Then uneven light, blur
(a lens that is not quite in focus, motion) and sensor noise. The rays depend only on the camera, so they
are computed once per renderer and each view costs one plane intersection and one texture lookup.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from app.calibration import CameraInfo
from calib.board import Board


@dataclass(frozen=True)
class Look:
    """Nuisance of one view."""

    blur_px: float = 0.7  # Gaussian sigma, px
    noise: float = 2.0  # grey levels, one sigma
    gain: float = 1.0
    gradient: float = 0.0  # brightness slope across the image

    @classmethod
    def random(cls, rng: np.random.Generator) -> Look:
        return cls(blur_px=float(rng.uniform(0.4, 1.2)), noise=float(rng.uniform(1.0, 3.5)),
                   gain=float(rng.uniform(0.75, 1.15)), gradient=float(rng.uniform(-0.3, 0.3)))


class BoardRenderer:
    def __init__(self, camera: CameraInfo, board: Board, supersample: int = 2, seed: int = 0) -> None:
        self.cam, self.board, self.ss = camera, board, supersample
        w, h = camera.width, camera.height
        off = (np.arange(supersample) + 0.5) / supersample - 0.5
        us = (np.arange(w)[:, None] + off[None, :]).ravel()
        vs = (np.arange(h)[:, None] + off[None, :]).ravel()
        uv = np.stack(np.meshgrid(us, vs), axis=-1).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 30, 1e-12)
        xy = cv2.undistortPoints(uv, camera.K, camera.D, criteria=crit).reshape(h * supersample, w * supersample, 2)
        self._rays = np.concatenate([xy, np.ones(xy.shape[:2] + (1,))], axis=2).astype(np.float64)
        # The sheet's texture at about 4 texels per sub-pixel sample at 0.4 m.
        ppm = float(np.clip(4 * supersample * camera.K[0, 0] / 0.4, 2000, 16000))
        self._tex, self._x0, self._y0 = board.texture(ppm)
        self._ppm = ppm
        rng = np.random.default_rng(seed)
        bg = cv2.GaussianBlur(rng.normal(0, 1, (h // 8 + 1, w // 8 + 1)).astype(np.float32), (0, 0), 1.5)
        self._background = 110.0 + 60.0 * cv2.resize(bg, (w, h), interpolation=cv2.INTER_CUBIC)

    def corners(self, T_camera_board: np.ndarray) -> np.ndarray:
        """True pixels of every board corner (n_corners, 2), in id order."""
        obj = self.board.all_object_points()
        cam = obj @ T_camera_board[:3, :3].T + T_camera_board[:3, 3]
        return self.cam.project(cam)

    def render(self, T_camera_board: np.ndarray, rng: np.random.Generator, look: Look | None = None) -> np.ndarray:
        """A grey uint8 image (height, width) of the board at T_camera_board."""
        look = look or Look()
        R, t = T_camera_board[:3, :3], T_camera_board[:3, 3]
        n = R[:, 2]
        denom = self._rays @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (n @ t) / denom
        pts = s[..., None] * self._rays - t
        bx = pts @ R[:, 0]
        by = pts @ R[:, 1]
        x0, y0, x1, y1 = self.board.extent()
        on = (s > 0) & (bx >= x0) & (bx < x1) & (by >= y0) & (by < y1)
        mapx = ((bx - self._x0) * self._ppm - 0.5).astype(np.float32)
        mapy = ((by - self._y0) * self._ppm - 0.5).astype(np.float32)
        mapx[~on], mapy[~on] = -10.0, -10.0
        sheet = cv2.remap(self._tex, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        # Print: ink at 8 %, paper at 90 % of the light.
        sheet = 20.0 + (sheet.astype(np.float32) / 255.0) * 205.0
        h, w, ss = self.cam.height, self.cam.width, self.ss
        sheet = sheet.reshape(h, ss, w, ss).mean(axis=(1, 3))
        cover = on.astype(np.float32).reshape(h, ss, w, ss).mean(axis=(1, 3))
        img = cover * sheet + (1 - cover) * self._background
        ramp = 1.0 + look.gradient * (np.arange(w, dtype=np.float32) / w - 0.5)
        img = img * look.gain * ramp[None, :]
        if look.blur_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), look.blur_px)
        img = img + rng.normal(0.0, look.noise, img.shape).astype(np.float32)
        return np.clip(np.round(img), 0, 255).astype(np.uint8)
