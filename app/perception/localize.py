"""From a detection's grasp pixel and the registered depth to a point in the base frame (paper eqs. 3–4),
with an uncertainty, and the cutting's yaw from its petiole → stem-end vector.

The grasp pixel is undistorted and back-projected to a ray. Its range along the ray comes from two
sources: the depth image (median of the valid pixels in a window, holes and outliers rejected) and the
intersection of the ray with the calibrated belt plane raised by half a stem (a cutting lies on the belt).
The plane is the more precise (calibrated to well under a millimetre, no sensor noise), the depth the more
robust to a cutting that does not lie on the belt (on top of another). So: where the two agree within
their uncertainties, fuse them by inverse variance; where they disagree, the cutting lies on something,
and the depth alone is used, with its larger variance. No valid depth: the plane alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from app.calibration import CameraInfo
from app.perception import refine

PETIOLE, STEM_END = 0, 1


@dataclass(frozen=True)
class LocalizerConfig:
    belt_height: float  # base z of the belt surface
    stem_half: float = 0.0024  # the stem axis above the belt (half of d = 4.8 mm)
    window: int = 7  # px, odd: the depth window around the grasp pixel
    plane_sigma: float = 0.0007  # m, along the ray: belt plane calibration and stem size spread
    depth_sigma_at_06: float = 0.001  # m at 0.6 m, growing with the square of the range
    agree_sigmas: float = 4.0
    pair_distance: tuple[float, float] = (0.02, 0.07)  # petiole ↔ stem end, m
    edge_margin: float = 2.0  # px: boxes reaching nearer the image edge are cut by it
    # m above the stem's axis that the detector's petiole pixels look at (its weights say: models.weights); a point
    # that high, placed at the axis's height, lies off it by its height times its distance from the camera's foot
    # over the camera's height, an error that grows across the view
    petiole_sight: float = 0.0
    refine: refine.RefineConfig = refine.RefineConfig()  # the cut end at full resolution


@dataclass(frozen=True)
class WorldPoint:
    """A detection in the base frame. cov is the 3×3 position covariance (m²); source says which range
    was used: 'fused', 'depth', 'plane'."""

    xyz: np.ndarray
    cov: np.ndarray
    cls: int
    conf: float
    pixel: tuple[float, float]
    source: str
    depth_valid: int  # valid depth pixels in the window


@dataclass(frozen=True)
class CuttingObservation:
    """One cutting seen in one frame: its petiole, and the yaw (petiole → cut end) where its stem end was
    paired (else NaN)."""

    petiole: WorldPoint
    yaw: float
    yaw_sigma: float
    stem_end: WorldPoint | None
    stamp: float
    # Share of the straight line petiole → cut end that is stem in the colour frame (refine.straightness); NaN
    # where unpaired or without colour
    straightness: float = math.nan


def robust_depth(depth_mm: np.ndarray, u: float, v: float, window: int) -> tuple[float, float, int]:
    """Median depth (m) of the valid pixels around (u, v), its standard error (m) and the count used.
    Holes (0) are skipped; values more than 3 MADs from the median are rejected. (nan, nan, 0) if none."""
    h, w = depth_mm.shape
    r = window // 2
    x, y = int(round(u)), int(round(v))
    patch = depth_mm[max(0, y - r) : min(h, y + r + 1), max(0, x - r) : min(w, x + r + 1)]
    vals = patch[patch > 0].astype(np.float64)
    if vals.size == 0:
        return math.nan, math.nan, 0
    med = np.median(vals)
    mad = np.median(np.abs(vals - med)) * 1.4826
    keep = vals[np.abs(vals - med) <= 3 * max(mad, 1.0)]
    sd = max(float(np.std(keep)), 0.5) / math.sqrt(keep.size)  # at least the 1 mm quantisation's spread
    return float(np.median(keep)) / 1000.0, sd / 1000.0, int(keep.size)


class Localizer:
    """Pure function of (camera, extrinsic, belt plane): pixel + depth → base point."""

    def __init__(self, camera: CameraInfo, T_base_camera: np.ndarray, cfg: LocalizerConfig) -> None:
        self.cam, self.T, self.cfg = camera, np.asarray(T_base_camera, dtype=float), cfg

    def ray(self, u: float, v: float) -> np.ndarray:
        """Unit-z ray [x, y, 1] in the camera frame through pixel (u, v), undistorted."""
        x, y = self.cam.undistort(np.array([[u, v]]))[0]
        return np.array([x, y, 1.0])

    def point(self, u: float, v: float, depth_mm: np.ndarray | None, cls: int = PETIOLE,
              conf: float = 1.0, above: float = 0.0) -> WorldPoint:
        """The point on the stem's axis under what (u, v) sees `above` it (m): 0 for a point labelled on the axis,
        stem_half for a pixel of the stem's top surface (an edge found in the image), the detector's
        petiole_sight for its petiole boxes."""
        cfg = self.cfg
        ray = self.ray(u, v)
        R, t = self.T[:3, :3], self.T[:3, 3]
        d_base = R @ ray
        plane_z = cfg.belt_height + cfg.stem_half + above
        s_plane = (plane_z - t[2]) / d_base[2] if abs(d_base[2]) > 1e-9 else math.nan
        var_plane = (cfg.plane_sigma / abs(d_base[2])) ** 2 if abs(d_base[2]) > 1e-9 else math.inf
        if depth_mm is not None:
            z, sd, n = robust_depth(depth_mm, u, v, cfg.window)
        else:
            z, sd, n = math.nan, math.nan, 0
        if n:
            # Depth is the range along the optical axis to the stem's top, half a stem above its centre.
            z = z + cfg.stem_half - above
            sensor = cfg.depth_sigma_at_06 * (z / 0.6) ** 2
            var_depth = sd**2 + (sensor / math.sqrt(n)) ** 2 + (0.5 * cfg.stem_half) ** 2
        if n and math.isfinite(s_plane) and abs(z - s_plane) <= cfg.agree_sigmas * math.sqrt(var_depth + var_plane):
            wgt = var_plane / (var_plane + var_depth)
            s, var, source = wgt * z + (1 - wgt) * s_plane, var_plane * var_depth / (var_plane + var_depth), "fused"
        elif n:
            s, var, source = z, var_depth, "depth"
        elif math.isfinite(s_plane):
            s, var, source = s_plane, var_plane, "plane"
        else:
            raise ValueError(f"pixel ({u:.1f}, {v:.1f}): no valid depth and the ray misses the belt plane")
        p_cam = s * ray
        # Lateral: a pixel's worth of error at this range, in each image direction; range: var along the ray.
        px_sigma = 1.0 / self.cam.K[0, 0] * s
        cov_cam = np.diag([px_sigma**2, px_sigma**2, 0.0])
        cov_cam = cov_cam + var * np.outer(ray, ray)  # p = s·ray: the range's variance along the ray
        xyz = R @ p_cam + t - np.array([0.0, 0.0, above])
        return WorldPoint(xyz, R @ cov_cam @ R.T, cls, conf, (u, v), source, n)

    def _inside(self, box: tuple[float, float, float, float]) -> bool:
        m = self.cfg.edge_margin
        return box[0] >= m and box[1] >= m and box[2] <= self.cam.width - m and box[3] <= self.cam.height - m

    def observe(self, detections: list, depth_mm: np.ndarray | None, stamp: float,
                rgb: np.ndarray | None = None) -> list[CuttingObservation]:
        """Detections (with .cls, .conf, .grasp (u, v)) of one frame → one observation per petiole, its yaw
        from the stem end paired with it (Hungarian on the world distance, gated by the stem's geometry); with
        the colour frame, each paired stem end refined to the strip's end at full resolution (app.perception.
        refine)."""
        # A box the image edge cuts has its centre pulled inwards: not the petiole's position.
        whole = [d for d in detections if self._inside(d.box)]
        pets = [self.point(*d.grasp, depth_mm, PETIOLE, d.conf, self.cfg.petiole_sight)
                for d in whole if d.cls == PETIOLE]
        ends = [self.point(*d.grasp, depth_mm, STEM_END, d.conf) for d in whole if d.cls == STEM_END]
        pairs: dict[int, int] = {}
        if pets and ends:
            lo, hi = self.cfg.pair_distance
            cost = np.array([[np.linalg.norm(p.xyz[:2] - e.xyz[:2]) for e in ends] for p in pets])
            gated = np.where((cost >= lo) & (cost <= hi), cost, 1e6)
            rows, cols = linear_sum_assignment(gated)
            pairs = {int(r): int(c) for r, c in zip(rows, cols, strict=True) if gated[r, c] < 1e6}
        out = []
        for i, p in enumerate(pets):
            if i in pairs:
                e = ends[pairs[i]]
                at = refine.cut_end(rgb, p.pixel, e.pixel, self.cfg.refine) if rgb is not None else None
                if at is not None:
                    e = self.point(*at, depth_mm, STEM_END, e.conf, above=self.cfg.stem_half)
                straight = refine.straightness(rgb, p.pixel, e.pixel, self.cfg.refine) if rgb is not None else math.nan
                dx, dy = e.xyz[:2] - p.xyz[:2]
                length = math.hypot(dx, dy)
                sig = math.sqrt(p.cov[0, 0] + p.cov[1, 1] + e.cov[0, 0] + e.cov[1, 1]) / max(length, 1e-3)
                out.append(CuttingObservation(p, math.atan2(dy, dx), sig, e, stamp, straight))
            else:
                out.append(CuttingObservation(p, math.nan, math.inf, None, stamp))
        return out
