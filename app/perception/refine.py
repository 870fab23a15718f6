"""The cut end at full resolution: where the stem strip ends along its axis, to a fraction of a pixel.

The detector sees the frame letterboxed to half its size and places a stem end box's centre to about a pixel
there (a millimetre on the belt), now and then several (on a root, under a leaf), and the depth the cell
sticks to follows the cut end one for one. The stem is a green strip on a grey belt, so along its axis (from
the petiole through the detected end) the colour's greenness falls from the stem's to the belt's at the cut
end: the steepest point of the first such fall from the bare stem outwards, averaged across the strip, is the
end. Where the profile is not a clean step (a neighbour's leaf or stem beyond the end, the image edge) there
is no refinement and the detector's point stands.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class RefineConfig:
    step: float = 0.25  # px between profile samples along the axis
    reach: float = 14.0  # px beyond the detected end the profile covers (the detector's p95 is about 9 px)
    across: float = 2.0  # px each side of the axis averaged (the strip is about 11 px wide at 0.6 m)
    # The stem's level is taken this share of the way from the detected end back to the petiole (bare stem: the
    # lowest leaves grow at the petiole), and the end is looked for from the nearer of the two outwards.
    inside: tuple[float, float] = (0.35, 0.2)
    outside: tuple[float, float] = (6.0, 12.0)  # px beyond the detected end where the belt's level is taken
    min_contrast: float = 15.0  # greenness levels between stem and belt, at least
    max_outside: float = 0.4  # the level beyond the end, at most this share of the stem's (above the belt's)
    # Either side of the edge found (px from it): stem on the one, belt on the other. A leaf is a duller green
    # than the stem (about 0.6 of it): the fall at a neighbour's leaf lying over the end is not the end.
    flank: tuple[float, float] = (2.0, 7.0)
    min_inside: float = 0.75


def greenness(rgb: np.ndarray) -> np.ndarray:
    """G − (R + B)/2 per pixel (float32): high on stems and leaves, near zero on the grey belt and pale roots."""
    f = rgb.astype(np.float32)
    return f[..., 1] - 0.5 * (f[..., 0] + f[..., 2])


def cut_end(rgb: np.ndarray, petiole_px: tuple[float, float], end_px: tuple[float, float],
            cfg: RefineConfig | None = None) -> tuple[float, float] | None:
    """The cut end's pixel in an (h, w, 3) frame refined along the axis petiole → end, or None where the
    profile there is not a clean end of a stem."""
    cfg = cfg or RefineConfig()
    p, e = np.asarray(petiole_px, dtype=np.float64), np.asarray(end_px, dtype=np.float64)
    axis = e - p
    n = float(np.linalg.norm(axis))
    if n < 2 * cfg.reach:
        return None
    d = axis / n
    perp = np.array([-d[1], d[0]])
    back, near = cfg.inside[0] * n, cfg.inside[1] * n
    t = np.arange(-back, cfg.reach + 1e-9, cfg.step)
    s = np.arange(-cfg.across, cfg.across + 1e-9, 1.0)
    pts = e[None, None, :] + t[:, None, None] * d + s[None, :, None] * perp
    h, w = rgb.shape[:2]
    x0, y0 = int(math.floor(pts[..., 0].min())), int(math.floor(pts[..., 1].min()))
    x1, y1 = int(math.ceil(pts[..., 0].max())) + 1, int(math.ceil(pts[..., 1].max())) + 1
    if x0 < 0 or y0 < 0 or x1 > w or y1 > h:
        return None
    green = greenness(rgb[y0:y1, x0:x1])  # the profile's neighbourhood only: a frame's worth would cost more
    mx, my = (pts[..., 0] - x0).astype(np.float32), (pts[..., 1] - y0).astype(np.float32)
    prof = cv2.remap(green, mx, my, cv2.INTER_LINEAR).mean(axis=1)
    level_in = float(np.median(prof[t <= -near]))
    level_out = float(np.median(prof[(t >= cfg.outside[0]) & (t <= cfg.outside[1])]))
    if level_in - level_out < cfg.min_contrast or level_out > cfg.max_outside * level_in:
        return None
    half = 0.5 * (level_in + level_out)
    # The first crossing outwards from inside the stem: the strip's end, not a root's or a leaf's beyond it.
    start = int(np.searchsorted(t, -near))
    below = np.nonzero(prof[start:] < half)[0]
    if not below.size:
        return None
    k = start + int(below[0])
    # The steepest fall within a pixel of that crossing: a blurred step's edge, which roots as pale as a pedestal
    # beyond it (they lift the far level, and with it the half-way crossing) do not move.
    grad = np.gradient(prof, cfg.step)
    w = int(round(1.0 / cfg.step))
    lo_k, hi_k = max(k - w, 1), min(k + w, len(t) - 2)
    j = lo_k + int(np.argmin(grad[lo_k : hi_k + 1]))
    g0, g1, g2 = grad[j - 1], grad[j], grad[j + 1]
    den = g0 - 2 * g1 + g2
    tk = t[j] + (0.5 * (g0 - g2) / den * cfg.step if den > 0 else 0.0)
    if not math.isfinite(tk):
        return None
    a, b = cfg.flank
    before, after = prof[(t >= tk - b) & (t <= tk - a)], prof[(t >= tk + a) & (t <= tk + b)]
    belt_like = level_out + cfg.max_outside * (level_in - level_out)
    if (not before.size or not after.size or float(np.median(before)) < cfg.min_inside * level_in
            or float(after.max()) >= half or float(np.median(after)) > belt_like):
        return None
    u, v = e + tk * d
    return float(u), float(v)


def straightness(rgb: np.ndarray, petiole_px: tuple[float, float], end_px: tuple[float, float],
                 cfg: RefineConfig | None = None, span: tuple[float, float] = (0.15, 0.85)) -> float:
    """The share of the straight line from the petiole to the cut end (its `span`, clear of the petiole's leaves
    and the end's roots) along which the colour is stem or leaf: at least 0.3 of the greenness of the line's
    greenest fifth (a leaf over the stem is about 0.6 of it, the belt near 0). A stem kinked or broken between
    them leaves the line over the belt; NaN where the line leaves the frame."""
    cfg = cfg or RefineConfig()
    p, e = np.asarray(petiole_px, dtype=np.float64), np.asarray(end_px, dtype=np.float64)
    n = float(np.linalg.norm(e - p))
    if n < 4.0:
        return math.nan
    d = (e - p) / n
    perp = np.array([-d[1], d[0]])
    t = np.arange(span[0] * n, span[1] * n + 1e-9, 1.0)
    s = np.arange(-1.0, 1.0 + 1e-9, 1.0)
    pts = p[None, None, :] + t[:, None, None] * d + s[None, :, None] * perp
    h, w = rgb.shape[:2]
    x0, y0 = int(math.floor(pts[..., 0].min())), int(math.floor(pts[..., 1].min()))
    x1, y1 = int(math.ceil(pts[..., 0].max())) + 1, int(math.ceil(pts[..., 1].max())) + 1
    if x0 < 0 or y0 < 0 or x1 > w or y1 > h:
        return math.nan
    green = greenness(rgb[y0:y1, x0:x1])
    mx, my = (pts[..., 0] - x0).astype(np.float32), (pts[..., 1] - y0).astype(np.float32)
    prof = cv2.remap(green, mx, my, cv2.INTER_LINEAR).mean(axis=1)
    level = max(float(np.percentile(prof, 80)), cfg.min_contrast)
    return float(np.mean(prof >= 0.3 * level))
