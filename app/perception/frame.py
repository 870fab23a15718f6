"""The value every frame source produces."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Frame:
    """Colour (H, W, 3) uint8 RGB and depth (H, W) uint16 millimetres registered to it (0 = no depth),
    the capture time on the cell's clock (s), and the sequence number of the source."""

    rgb: np.ndarray
    depth: np.ndarray
    stamp: float
    seq: int
