"""What the LeTMC-520 sees over the belt: colour and registered depth of cuttings lying on it.

A top-down scene of flat parts (stem strips, leaves, roots) at known heights, projected through the
calibrated camera model (intrinsics with distortion, hand–eye extrinsic), filled with sub-pixel accuracy,
then lit, blurred and noised. Depth follows a structured-light camera at 0.6 m: noise growing with the
square of the distance, quantised to 1 mm, holes at depth edges, in the projector's shadow beside raised
parts, and on thin leaves. The same renderer makes training images and is the simulated camera.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from app.calibration import CameraInfo
from app.perception.frame import Frame
from app.sim.cuttings import Placed

SHIFT = 4  # sub-pixel bits for cv2.fillPoly
# A part's coverage of each pixel is drawn this many times finer and averaged down: cv2.fillPoly's own
# anti-aliasing lays a part's edge 0.7 px outside its outline (every part drawn fat against its own truth).
COVERAGE_SCALE = 4
PETIOLE_BOX = 0.022  # m: side of the labelled square around the petiole
STEM_END_BOX = 0.016


@dataclass(frozen=True)
class Truth:
    """Ground truth of one visible cutting in a frame."""

    ident: int
    petiole_px: tuple[float, float]
    stem_end_px: tuple[float, float]
    petiole_xyz: tuple[float, float, float]  # base frame, on the stem axis
    stem_end_xyz: tuple[float, float, float]
    yaw: float  # petiole → cut end direction in the belt plane, base frame
    petiole_box: tuple[float, float, float, float]  # x1 y1 x2 y2, frame pixels
    stem_end_box: tuple[float, float, float, float]
    petiole_visible: float  # fraction of the petiole box area not covered by leaves above it
    kind: str = "fit"  # or the twin's kind of unfit cutting (app.sim.world: short, long, broken, crossed)


@dataclass(frozen=True)
class Look:
    """Per-frame appearance: the nuisance variables of a real line."""

    gain: float = 1.0
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    gradient: float = 0.0  # brightness slope across the image
    blur_px: float = 0.0
    noise: float = 3.0  # grey levels, one sigma

    @classmethod
    def random(cls, rng: np.random.Generator) -> Look:
        return cls(gain=float(rng.uniform(0.7, 1.3)), tint=tuple(float(x) for x in rng.uniform(0.9, 1.1, 3)),
                   gradient=float(rng.uniform(-0.25, 0.25)), blur_px=float(rng.choice([0.0, rng.uniform(0.3, 1.4)])),
                   noise=float(rng.uniform(1.5, 6.0)))


def _coverage(px: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """0–255: how much of each pixel (centres at integers) the polygon px covers, from a grid COVERAGE_SCALE
    times finer (a fine pixel counts where its centre lies inside, to an eighth of a pixel)."""
    k = COVERAGE_SCALE
    fine = np.zeros((shape[0] * k, shape[1] * k), np.uint8)
    pts = np.round(((px + 0.5) * k - 0.5) * (1 << SHIFT)).astype(np.int32).reshape(-1, 1, 2)
    cv2.fillPoly(fine, [pts], 255, lineType=cv2.LINE_8, shift=SHIFT)
    return cv2.resize(fine, (shape[1], shape[0]), interpolation=cv2.INTER_AREA)


class Renderer:
    """Renders frames of cuttings on the belt for one camera (intrinsics + T_base_camera)."""

    def __init__(self, camera: CameraInfo, T_base_camera: np.ndarray, belt_height: float, seed: int = 0) -> None:
        self.cam = camera
        self.T_camera_base = np.linalg.inv(T_base_camera)
        self.belt_height = belt_height
        rng = np.random.default_rng(seed)
        # A belt texture twice the image wide, scrolled as the belt runs.
        h, w = camera.height, camera.width
        base = rng.normal(0, 1, (h // 4, w // 2)).astype(np.float32)
        base = cv2.GaussianBlur(base, (0, 0), 1.2)
        base = cv2.resize(base, (2 * w, h), interpolation=cv2.INTER_LINEAR)
        fine = cv2.GaussianBlur(rng.normal(0, 1, (h, 2 * w)).astype(np.float32), (0, 0), 0.7)
        self._belt = 52.0 + 7.0 * base + 4.0 * fine
        self._belt_rgb = np.array([0.92, 1.0, 1.02], np.float32)
        # The belt plane's depth in this camera (mm) for every pixel.
        self._belt_depth = self._plane_depth(belt_height)
        # Sensor noise: one bank larger than a frame, viewed at a random offset each frame. Drawing millions
        # of fresh normals per frame would cost more than the whole scene.
        m = 64
        self._n_rgb = rng.normal(0, 1, (h + m, w + m, 3)).astype(np.float32)
        self._n_grey = rng.normal(0, 1, (h + m, w + m)).astype(np.float32)
        self._u = rng.random((h + m, w + m)).astype(np.float32)
        self._margin = m

    def _plane_depth(self, z_base: float) -> np.ndarray:
        """Camera-frame z (m) of the horizontal plane z = z_base seen through each pixel."""
        h, w = self.cam.height, self.cam.width
        uv = np.stack(np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64)), -1)
        xy = self.cam.undistort(uv.reshape(-1, 2))
        rays = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
        R, t = self.T_camera_base[:3, :3], self.T_camera_base[:3, 3]
        # Plane in the camera frame: n·X = c with n = R·e_z, c = n·(R·(0,0,z) + t).
        n = R[:, 2]
        c = n @ (R @ np.array([0.0, 0.0, z_base]) + t)
        s = c / (rays @ n)
        return (s * rays[:, 2]).reshape(h, w).astype(np.float32)

    def pixel(self, xyz_base: np.ndarray) -> np.ndarray:
        """Base points (N, 3) → frame pixels (N, 2)."""
        p = np.atleast_2d(xyz_base)
        cam = p @ self.T_camera_base[:3, :3].T + self.T_camera_base[:3, 3]
        return self.cam.project(cam)

    def _camera_z(self, xyz_base: np.ndarray) -> np.ndarray:
        return (np.atleast_2d(xyz_base) @ self.T_camera_base[:3, :3].T + self.T_camera_base[:3, 3])[:, 2]

    def render(self, placed: list[Placed], rng: np.random.Generator, stamp: float = 0.0, seq: int = 0,
               belt_offset: float = 0.0, look: Look | None = None) -> tuple[Frame, list[Truth]]:
        """One frame of the cuttings in `placed` (drawn in order: later ones lie on top)."""
        look = look or Look()
        h, w = self.cam.height, self.cam.width
        fx = self.cam.K[0, 0]
        off = int(round(belt_offset * fx / 0.6)) % w
        img = np.repeat(self._belt[:, off : off + w, None], 3, axis=2) * self._belt_rgb
        depth = self._belt_depth.copy()
        shadow = np.zeros((h, w), np.float32)
        top_mask = np.zeros((h, w), np.uint8)  # leaves above a stem, for the petiole's visibility
        thin = np.zeros((h, w), np.uint8)
        drawn = []
        for pl in placed:
            for part in pl.cutting.parts:
                uvh = np.column_stack([part.poly, np.full(len(part.poly), part.height)])
                world = pl.to_world(uvh, self.belt_height)
                px = self.pixel(world)
                x0, y0 = np.floor(px.min(axis=0)).astype(int) - 8
                x1, y1 = np.ceil(px.max(axis=0)).astype(int) + 8
                x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
                if x1 <= x0 or y1 <= y0:
                    continue
                pts = np.round((px - [x0, y0]) * (1 << SHIFT)).astype(np.int32).reshape(-1, 1, 2)
                mask = _coverage(px - [x0, y0], (y1 - y0, x1 - x0))
                # Soft shadow on the belt, light from above and slightly behind.
                sh = np.zeros_like(mask)
                cv2.fillPoly(sh, [pts + np.array([3 << SHIFT, 4 << SHIFT], np.int32)], 255, shift=SHIFT)
                roi = (slice(y0, y1), slice(x0, x1))
                shadow[roi] = np.maximum(shadow[roi], sh * np.float32((0.3 + 40 * part.height) / 255.0))
                drawn.append((pl, part, world, roi, mask))
        img *= (1.0 - 0.4 * np.clip(shadow, 0, 1))[:, :, None]
        for pl, part, world, roi, mask in drawn:
            m = (mask.astype(np.float32) / 255.0)[:, :, None]
            color = np.array(part.color, np.float32)
            if part.kind == "stem":
                # Cylinder shading across the strip: brighter along its axis.
                ends = np.array([[0.0, 0.0, part.height], [pl.cutting.length, 0.0, part.height]])
                ax = self.pixel(pl.to_world(ends, self.belt_height)) - [roi[1].start, roi[0].start]
                dvec = ax[1] - ax[0]
                nrm = np.array([-dvec[1], dvec[0]]) / (np.linalg.norm(dvec) + 1e-9)
                yy, xx = np.mgrid[0 : mask.shape[0], 0 : mask.shape[1]]
                dist = np.abs((xx - ax[0, 0]) * nrm[0] + (yy - ax[0, 1]) * nrm[1])
                half = max(pl.cutting.stem_major * fx / 0.6 / 2, 1.0)
                col = color * (1.15 - 0.35 * np.clip(dist / half, 0, 1) ** 2)[:, :, None]
            else:
                col = color
            img[roi] = img[roi] * (1 - m) + col * m
            inside = mask > 127
            z = np.float32(self._camera_z(world).mean())
            depth[roi] = np.where(inside, np.minimum(depth[roi], z), depth[roi])
            if part.thin:
                thin[roi] = np.maximum(thin[roi], mask)
            if part.height > pl.cutting.stem_minor:
                top_mask[roi] = np.maximum(top_mask[roi], mask)
            elif part.kind == "stem":  # a stem drawn later covers leaves that were above earlier stems
                top_mask[roi] = np.where(inside, 0, top_mask[roi]).astype(np.uint8)
        truths = [t for t in (self._truth(pl, top_mask) for pl in placed) if t is not None]
        return Frame(self._finish(img, look, rng), self._depth_mm(depth, thin, rng), stamp, seq), truths

    def _truth(self, pl: Placed, top_mask: np.ndarray) -> Truth | None:
        h, w = self.cam.height, self.cam.width
        pet, end = pl.petiole(self.belt_height), pl.stem_end(self.belt_height)
        px = self.pixel(np.stack([pet, end]))

        def box(centre: np.ndarray, side: float) -> tuple[float, float, float, float]:
            c, s = math.cos(pl.heading), math.sin(pl.heading)
            a = side / 2
            corners = np.array([[dx * c - dy * s, dx * s + dy * c, 0.0] for dx in (-a, a) for dy in (-a, a)]) + centre
            q = self.pixel(corners)
            x1, y1 = np.clip(q.min(axis=0), 0, [w - 1, h - 1])
            x2, y2 = np.clip(q.max(axis=0), 0, [w - 1, h - 1])
            return float(x1), float(y1), float(x2), float(y2)

        if not (0 <= px[0, 0] < w and 0 <= px[0, 1] < h and 0 <= px[1, 0] < w and 0 <= px[1, 1] < h):
            return None
        pb, eb = box(pet, PETIOLE_BOX), box(end, STEM_END_BOX)
        x1, y1, x2, y2 = (int(round(v)) for v in pb)
        area = top_mask[y1 : y2 + 1, x1 : x2 + 1]
        covered = float((area > 127).mean()) if area.size else 0.0
        return Truth(pl.ident, (float(px[0, 0]), float(px[0, 1])), (float(px[1, 0]), float(px[1, 1])),
                     tuple(float(v) for v in pet), tuple(float(v) for v in end), pl.yaw, pb, eb, 1.0 - covered)

    def _finish(self, img: np.ndarray, look: Look, rng: np.random.Generator) -> np.ndarray:
        w = self.cam.width
        ramp = 1.0 + look.gradient * (np.arange(w, dtype=np.float32) / w - 0.5)
        img = img * (look.gain * ramp)[None, :, None] * np.array(look.tint, np.float32)
        if look.blur_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), look.blur_px)
        img += look.noise * self._bank(self._n_grey, rng)[:, :, None]
        img += (look.noise / 2) * self._bank(self._n_rgb, rng)
        return np.clip(img, 0, 255).astype(np.uint8)

    def _bank(self, bank: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        h, w = self.cam.height, self.cam.width
        dy, dx = rng.integers(0, self._margin, 2)
        return bank[dy : dy + h, dx : dx + w]

    def _depth_mm(self, depth_m: np.ndarray, thin: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        h, w = depth_m.shape
        sigma = 0.001 * (depth_m / 0.6) ** 2
        z = depth_m + self._bank(self._n_grey, rng) * sigma
        mm = np.round(z * 1000.0)
        # Holes: at depth edges, in the projector's shadow (offset along image x), on thin leaves, speckle.
        gx = np.abs(cv2.Sobel(depth_m, cv2.CV_32F, 1, 0, ksize=3))
        gy = np.abs(cv2.Sobel(depth_m, cv2.CV_32F, 0, 1, ksize=3))
        edge = cv2.dilate(((gx + gy) > 0.002).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        holes = edge & (self._bank(self._u, rng) < 0.7)
        raised = (depth_m < self._belt_depth - 0.002).astype(np.uint8)
        proj_shadow = (np.roll(raised, 6, axis=1) > 0) & (raised == 0)
        holes |= proj_shadow
        blobs = cv2.GaussianBlur(rng.random((h // 8, w // 8)).astype(np.float32), (0, 0), 1.0)
        blobs = cv2.resize(blobs, (w, h), interpolation=cv2.INTER_NEAREST) > 0.55
        holes |= (thin > 127) & blobs
        holes |= self._bank(self._u, rng) < 0.005
        mm[holes] = 0
        return np.clip(mm, 0, 65535).astype(np.uint16)
