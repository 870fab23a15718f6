"""The detector the perception thread calls on each camera frame: petioles (grasp points) in frame pixels.

One Detector wraps one backend (models.runtime: torch on CPU/CUDA, or onnxruntime with TensorRT where present)
and the shared pre- and postprocessing of models.processing, so a model gives the same boxes on every backend.
It warms the backend up at construction (CUDA kernels, a TensorRT engine build or cache load), so the first
real frame is as fast as the rest.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from models import processing
from models.runtime import Backend, open_backend


@dataclass(frozen=True)
class Detection:
    """One object in a frame; pixels of the frame the detector was given (u right, v down)."""

    cls: int
    name: str
    conf: float
    box: tuple[float, float, float, float]  # x1, y1, x2, y2
    grasp: tuple[float, float]  # (u, v) the box centre: for a petiole, where the gripper closes


class Detector:
    def __init__(self, backend: Backend, *, conf_thres: float = processing.CONF_THRES,
                 iou_thres: float = processing.IOU_THRES, max_det: int = processing.MAX_DET,
                 warmup: int = 2) -> None:
        if not (0.0 <= conf_thres < 1.0 and 0.0 < iou_thres <= 1.0):
            raise ValueError(f"thresholds must be conf in [0, 1) and IoU in (0, 1], got {conf_thres}, {iou_thres}")
        if max_det < 1:
            raise ValueError(f"max_det must be ≥ 1, got {max_det}")
        self.backend = backend
        self.conf_thres, self.iou_thres, self.max_det = conf_thres, iou_thres, max_det
        # m above the stem's axis that its petiole pixels look at (the localiser places them there)
        self.petiole_sight: float = getattr(backend, "petiole_sight", 0.0)
        blank = np.zeros((1, 3, *backend.input_hw), dtype=np.float32)
        for _ in range(warmup):
            backend(blank)

    @classmethod
    def open(cls, weights: str | Path, *, device: str = "cpu", half: bool = False,
             providers: Sequence[str] | None = None, conf_thres: float = processing.CONF_THRES,
             iou_thres: float = processing.IOU_THRES, max_det: int = processing.MAX_DET) -> Detector:
        """From our weights file (torch on device, fp16 if half) or an exported .onnx (onnxruntime, providers)."""
        backend = open_backend(weights, device=device, half=half, providers=providers)
        return cls(backend, conf_thres=conf_thres, iou_thres=iou_thres, max_det=max_det)

    def detect(self, frame_rgb: np.ndarray) -> list[Detection]:
        """Detections in an (h, w, 3) uint8 RGB frame, most confident first."""
        x, lb = processing.preprocess(frame_rgb, self.backend.input_hw)
        found = processing.postprocess(self.backend(x)[0], self.conf_thres, self.iou_thres, self.max_det)
        boxes = lb.boxes_to_frame(found[:, :4])
        names = self.backend.names
        return [
            Detection(cls=int(c), name=names[int(c)], conf=float(conf), box=(x1, y1, x2, y2),
                      grasp=((x1 + x2) / 2, (y1 + y2) / 2))
            for (x1, y1, x2, y2), conf, c in zip(boxes.tolist(), found[:, 4], found[:, 5], strict=True)
        ]
