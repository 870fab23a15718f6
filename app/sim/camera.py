"""The simulated LeTMC-520: the renderer looking at the twin's belt, as a FrameSource."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from app.calibration import CameraInfo
from app.perception.frame import Frame
from app.sim.render import Renderer, Truth
from app.sim.world import World


class SimCamera:
    """Frames of the world as it is at `now()` (simulated time); `truths` holds the last frame's truth,
    which the cell never sees and the twin's figures use."""

    def __init__(self, world: World, renderer: Renderer, rng: np.random.Generator,
                 now: Callable[[], float]) -> None:
        self.world, self.renderer, self.rng, self.now = world, renderer, rng, now
        self.camera: CameraInfo = renderer.cam
        self.truths: list[Truth] = []
        self._seq = 0

    def read(self, timeout: float = 1.0) -> Frame | None:
        t = self.now()
        self.world.advance(t)
        frame, self.truths = self.renderer.render(self.world.truth(), self.rng, stamp=t, seq=self._seq,
                                                  belt_offset=self.world.wc.belt_speed * t)
        self._seq += 1
        return frame

    def close(self) -> None:
        pass
