"""Procedural carnation cuttings: the stem, 4–5 opposite leaf pairs, the petiole (the lowest leaf–stem
junction, where the gripper holds), roots at the cut end; sizes spread as the paper's Table 1.

Geometry is in the cutting's own frame on the belt: u along the stem from the cut end (u = 0) to the tip,
v across it in the belt plane, h the height above the belt. All lengths in metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np


@dataclass(frozen=True)
class Part:
    """A filled polygon of a cutting: vertices (K, 2) in (u, v), its height above the belt, colour (RGB
    0–255) and kind ('stem', 'leaf', 'root')."""

    poly: np.ndarray
    height: float
    color: tuple[float, float, float]
    kind: str
    thin: bool = False  # depth cameras lose thin leaves


@dataclass(frozen=True)
class Cutting:
    length: float
    stem_major: float  # D, across the stem in the belt plane
    stem_minor: float  # d, its height lying on the belt
    petiole_u: float  # distance of the petiole from the cut end along the stem
    parts: tuple[Part, ...]
    mass: float = 0.0025
    # Where the cut end lies (u, v): (0, 0) but for a stem broken between petiole and cut end, whose lower piece
    # turned about the break.
    cut_end: tuple[float, float] = (0.0, 0.0)
    unfit: str = ""  # the twin's truth: "" fit, else "short", "long" or "broken" (its feeder's "crossed" aside)

    @property
    def petiole_local(self) -> np.ndarray:
        """(u, v, h) of the grasp point: on the stem axis at the petiole."""
        return np.array([self.petiole_u, 0.0, self.stem_minor / 2])

    @property
    def stem_end_local(self) -> np.ndarray:
        return np.array([self.cut_end[0], self.cut_end[1], self.stem_minor / 2])

    @property
    def end_distance(self) -> float:
        """m from the petiole to the cut end, straight (petiole_u, but for a broken stem)."""
        return float(math.hypot(self.petiole_u - self.cut_end[0], self.cut_end[1]))


@dataclass(frozen=True)
class Placed:
    """A cutting lying on the belt: its cut end at (x, y) in base coordinates, the stem pointing from the
    cut end along `heading` (rad) towards the tip; `lift` raises it (lying on another cutting)."""

    cutting: Cutting
    x: float
    y: float
    heading: float
    lift: float = 0.0
    ident: int = 0
    extra: dict = field(default_factory=dict)

    def to_world(self, uvh: np.ndarray, belt_height: float) -> np.ndarray:
        """(N, 3) local (u, v, h) → base (x, y, z)."""
        uvh = np.atleast_2d(uvh)
        c, s = math.cos(self.heading), math.sin(self.heading)
        x = self.x + uvh[:, 0] * c - uvh[:, 1] * s
        y = self.y + uvh[:, 0] * s + uvh[:, 1] * c
        return np.stack([x, y, belt_height + self.lift + uvh[:, 2]], axis=1)

    def petiole(self, belt_height: float) -> np.ndarray:
        return self.to_world(self.cutting.petiole_local, belt_height)[0]

    def stem_end(self, belt_height: float) -> np.ndarray:
        return self.to_world(self.cutting.stem_end_local, belt_height)[0]

    @property
    def yaw(self) -> float:
        """Direction from the petiole towards the cut end (the grasp pose's yaw), in (−π, π]."""
        return math.atan2(math.sin(self.heading + math.pi), math.cos(self.heading + math.pi))


def _leaf(base: np.ndarray, angle: float, length: float, width: float, n: int = 14) -> np.ndarray:
    """A lanceolate leaf from `base` (u, v) pointing at `angle` in the cutting frame."""
    t = np.linspace(0.0, 1.0, n)
    half = width / 2 * np.sin(np.pi * t**0.8) * (1 - 0.3 * t)
    side = np.concatenate([np.stack([t * length, half], 1), np.stack([t[::-1] * length, -half[::-1]], 1)])
    c, s = math.cos(angle), math.sin(angle)
    return base + side @ np.array([[c, s], [-s, c]])


def _shade(rgb: tuple[float, float, float], k: float) -> tuple[float, float, float]:
    return tuple(float(np.clip(x * k, 0, 255)) for x in rgb)


# Unfit cuttings' own spreads (petiole → cut end, m; the break's place as a share of it and its angle, rad): well
# outside the fit spread, as a grader's bin sees them.
SHORT = (0.022, 0.029)
LONG = (0.053, 0.065)
BREAK_AT = (0.35, 0.65)
BREAK_ANGLE = (math.radians(30), math.radians(55))


def _turn(poly: np.ndarray, about: np.ndarray, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return about + (poly - about) @ np.array([[c, s], [-s, c]])


@dataclass(frozen=True)
class Variety:
    """What sets one variety's cuttings apart from the paper's: the leaves' mean colour (RGB 0–255) and the
    stem's thickness as a multiple of the paper's. Another variety is what a cell's own photos teach the
    detector (`python -m app record export`)."""

    leaf_rgb: tuple[float, float, float] = (88.0, 128.0, 108.0)
    stem_scale: float = 1.0

    def __post_init__(self) -> None:
        if len(self.leaf_rgb) != 3 or not all(0.0 <= float(c) <= 255.0 for c in self.leaf_rgb):
            raise ValueError(f"leaf colour: three values 0–255, not {self.leaf_rgb!r}")
        if not 0.5 <= self.stem_scale <= 2.0:
            raise ValueError(f"stem thickness: a multiple from 0.5 to 2 of the paper's, not {self.stem_scale!r}")


PAPER = Variety()


def sample(rng: np.random.Generator, unfit: str = "", variety: Variety = PAPER) -> Cutting:
    """One cutting with the paper's spread: plant height ~16 cm (cut end to the top leaves' tips), stem section
    D 6.4 mm, d 4.8 mm (times the variety's stem_scale); or an unfit one: "short" or "long" between petiole and
    cut end, or "broken" between them (the lower piece turned)."""
    height = float(np.clip(rng.normal(0.161, 0.009), 0.13, 0.19))
    D = float(np.clip(rng.normal(0.006425, 0.0004), 0.0052, 0.0076)) * variety.stem_scale
    d = float(np.clip(rng.normal(0.004799, 0.0003), 0.0040, 0.0058)) * variety.stem_scale
    petiole = float(np.clip(rng.normal(0.040, 0.003), 0.032, 0.048))
    if unfit == "short":
        petiole = float(rng.uniform(*SHORT))
    elif unfit == "long":
        petiole = float(rng.uniform(*LONG))
    elif unfit not in ("", "broken"):
        raise ValueError(f"unfit: 'short', 'long' or 'broken', not {unfit!r}")
    green = np.array(variety.leaf_rgb, float) * rng.uniform(0.8, 1.2) + rng.normal(0, 6, 3)
    stem_rgb = tuple(np.clip(green * np.array([1.15, 1.18, 0.95]), 0, 255))
    parts: list[Part] = []
    # Roots: thin pale strands from the cut end, backwards.
    for _ in range(int(rng.integers(0, 6))):
        ang = math.pi + rng.normal(0, 0.5)
        ln = rng.uniform(0.008, 0.03)
        w = rng.uniform(0.0006, 0.0012)
        parts.append(Part(_leaf(np.array([0.0, rng.normal(0, D / 4)]), ang, ln, w, 6), 0.0006,
                          tuple(np.clip(rng.normal([200, 190, 160], 12), 0, 255)), "root", thin=True))
    if unfit == "broken":  # where and how far, drawn before the leaves (the draws in the order they always came)
        at = petiole * float(rng.uniform(*BREAK_AT))
        angle = float(rng.uniform(*BREAK_ANGLE)) * float(rng.choice([-1.0, 1.0]))
    # Nodes: the petiole, then 3–4 more towards the tip, closer together. Plant height is measured from the cut
    # end to the tip of the top leaves, so the stem ends short of it: where the highest leaf tip meets `height`.
    pairs = int(rng.integers(4, 6))
    gaps = np.sort(rng.uniform(0.0, 1.0, pairs - 1))[::-1]
    share = np.concatenate([[0.0], np.cumsum(gaps) / gaps.sum()])  # of the stem from the petiole to the top node
    leaves = []  # (node, angle, length, width, side, colour, height above the belt; negative: under the stem)
    for k in range(pairs):
        frac = k / max(pairs - 1, 1)
        ln = rng.uniform(0.045, 0.075) * (1.0 - 0.45 * frac)
        w = rng.uniform(0.006, 0.009) * (1.0 - 0.3 * frac)
        for side in (1.0, -1.0):
            ang = side * rng.uniform(0.25, 0.65)
            rgb = _shade(tuple(green), rng.uniform(0.85, 1.1))
            # Sometimes a leaf of the lowest pair folds back over the petiole.
            if k == 0 and rng.random() < 0.12:
                leaves.append((k, side * rng.uniform(2.2, 2.9), ln * 0.7, w, side, rgb, d + 0.0012))
            elif rng.random() < 0.25:
                leaves.append((k, ang, ln, w, side, rgb, d + 0.0008))
            else:
                leaves.append((k, ang, ln, w, side, rgb, -d * rng.uniform(0.3, 0.8)))
    top = 0.012  # the top node below the stem's tip
    # A leaf's tip at node k: petiole + (length − top − petiole)·share[k] + its reach along u; the least length
    # that takes any tip to `height` (the top node's share is 1, so one always does).
    length = min(petiole + (height - ln * math.cos(ang) - petiole) / share[k] + top
                 for k, ang, ln, *_ in leaves if share[k] > 0)
    # The stem: a flat strip of width D from the cut end to the tip, tapering slightly; a broken one in two, its
    # lower piece (with the roots) turned about the break.
    cut_end = (0.0, 0.0)
    if unfit == "broken":
        pivot = np.array([at, 0.0])
        parts = [replace(p, poly=_turn(p.poly, pivot, angle)) for p in parts]
        lower = np.array([[0.0, D / 2], [at + D / 2, D / 2], [at + D / 2, -D / 2], [0.0, -D / 2]])
        parts.append(Part(_turn(lower, pivot, angle), d, stem_rgb, "stem"))
        cut_end = tuple(float(v) for v in _turn(np.array([[0.0, 0.0]]), pivot, angle)[0])
        u = np.array([at, length])
    else:
        u = np.array([0.0, length])
    half = np.array([D / 2, D / 2 * 0.7])
    stem = np.concatenate([np.stack([u, half], 1), np.stack([u[::-1], -half[::-1]], 1)])
    stem_part = Part(stem, d, stem_rgb, "stem")
    nodes = petiole + (length - top - petiole) * share
    leaves_below, leaves_above = [], []
    for k, ang, ln, w, side, rgb, h in leaves:
        poly = _leaf(np.array([nodes[k], side * D * 0.3]), ang, ln, w)
        if h < 0:
            leaves_below.append(Part(poly, -h, rgb, "leaf", thin=True))
        else:
            leaves_above.append(Part(poly, h, rgb, "leaf", thin=True))
    parts.extend(leaves_below)
    parts.append(stem_part)
    parts.extend(leaves_above)
    return Cutting(length, D, d, petiole, tuple(parts), cut_end=cut_end, unfit=unfit)
