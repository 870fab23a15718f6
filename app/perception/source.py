"""Frame sources: where the perception thread's frames come from.

One small interface, as python-can's bus: `read(timeout)` gives the next Frame, or None when a finite source
(a recording) has no more; a camera that is missing raises CameraError when opened, one that stops delivering
raises CameraError from `read` once `timeout` has passed — never a hang. Implementations: the LeTMC-520
(`app.perception.letmc520`), MCAP replay (`app.record`), the twin's camera (`app.sim.plant`).
"""

from __future__ import annotations

from typing import Protocol

from app.calibration import CameraInfo
from app.errors import CellError
from app.perception.frame import Frame


class CameraError(CellError, RuntimeError):
    """The camera is missing, misconfigured or stopped delivering; the message says which and what to check."""


class FrameSource(Protocol):
    camera: CameraInfo  # the intrinsics the frames were taken with (colour; depth is registered to it)

    def read(self, timeout: float = 1.0) -> Frame | None:
        """The next frame; None at the end of a finite source; CameraError after `timeout` s without one."""

    def close(self) -> None:
        """Release the device or file; idempotent."""
