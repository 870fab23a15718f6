"""The one pre- and postprocessing of every backend (torch, onnxruntime, TensorRT) and of training.

Preprocessing letterboxes a frame into one fixed input shape: scaled to fit, aspect kept, centred, padded
with yolov5's grey 114. Training (next issue), torch and the ONNX export use the same shape and this same
function, so a model sees the same pixels everywhere and gives the same boxes. (yolov5 itself validates on
rectangles but runs detect.py and exports on squares unless told otherwise: the same weights then give
different boxes, a well-known trap this avoids.)

Shapes are (height, width) like torch's; a 1280×1024 (w×h) camera frame letterboxes into 640×512 (w×h),
DEFAULT_INPUT_HW = (512, 640): the rectangle of long side 640 at stride 32 that holds it without padding.

Postprocessing works on the networks' decoded output (N, 5 + nc) in input pixels: confidence = objectness ×
best class probability, class-aware NMS, then boxes back to frame pixels. All of it is numpy, so it is the
same code whatever produced the output.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

PAD_VALUE = 114  # yolov5's letterbox grey; models trained by yolov5 have seen it at every border
CONF_THRES = 0.25  # yolov5's defaults (detect.py, val.py)
IOU_THRES = 0.45
MAX_DET = 300
MAX_NMS = 30000  # candidates NMS considers at most, highest confidence first, as in yolov5
MAX_WH = 7680  # class offset for class-aware NMS: larger than any box, so classes never overlap


def fit_shape(frame_wh: tuple[int, int], long_side: int = 640, stride: int = 32) -> tuple[int, int]:
    """The input (h, w) for frames of frame_wh: long side = long_side, the other side rounded up to the stride."""
    w, h = frame_wh
    r = long_side / max(w, h)
    return math.ceil(h * r / stride) * stride, math.ceil(w * r / stride) * stride


CAMERA_WH = (1280, 1024)  # the LeTMC-520's colour frame
DEFAULT_INPUT_HW = fit_shape(CAMERA_WH)


@dataclass(frozen=True)
class Letterbox:
    """How a frame was put into the input: input = frame · scale + pad, per axis (x, y)."""

    frame_wh: tuple[int, int]
    input_hw: tuple[int, int]
    scale: tuple[float, float]
    pad: tuple[int, int]

    @classmethod
    def fit(cls, frame_wh: tuple[int, int], input_hw: tuple[int, int]) -> Letterbox:
        w, h = frame_wh
        ih, iw = input_hw
        r = min(iw / w, ih / h)
        nw, nh = round(w * r), round(h * r)
        # Per-axis scales of the rounded size, so the inverse is exact at the image edges.
        return cls(frame_wh, input_hw, (nw / w, nh / h), ((iw - nw) // 2, (ih - nh) // 2))

    @property
    def resized_wh(self) -> tuple[int, int]:
        return round(self.frame_wh[0] * self.scale[0]), round(self.frame_wh[1] * self.scale[1])

    def to_input(self, xy: np.ndarray) -> np.ndarray:
        """Frame pixels (…, 2) → input pixels."""
        return np.asarray(xy, dtype=np.float64) * self.scale + self.pad

    def to_frame(self, xy: np.ndarray) -> np.ndarray:
        """Input pixels (…, 2) → frame pixels."""
        return (np.asarray(xy, dtype=np.float64) - self.pad) / self.scale

    def boxes_to_frame(self, boxes: np.ndarray) -> np.ndarray:
        """(n, 4) x1 y1 x2 y2 in input pixels → frame pixels, clipped to the frame."""
        out = self.to_frame(boxes.reshape(-1, 2, 2)).reshape(-1, 4)
        w, h = self.frame_wh
        np.clip(out[:, 0::2], 0, w, out=out[:, 0::2])
        np.clip(out[:, 1::2], 0, h, out=out[:, 1::2])
        return out


def letterbox(frame: np.ndarray, input_hw: tuple[int, int] = DEFAULT_INPUT_HW) -> tuple[np.ndarray, Letterbox]:
    """An (h, w, 3) uint8 frame → the (ih, iw, 3) uint8 input image and the mapping between the two."""
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
        raise ValueError(f"expected an (h, w, 3) uint8 frame, got {frame.shape} {frame.dtype}")
    lb = Letterbox.fit((frame.shape[1], frame.shape[0]), input_hw)
    nw, nh = lb.resized_wh
    if (nw, nh) != (frame.shape[1], frame.shape[0]):
        # INTER_AREA averages when shrinking (no aliasing), as yolov5's loader does for validation images.
        interp = cv2.INTER_AREA if nw < frame.shape[1] else cv2.INTER_LINEAR
        frame = cv2.resize(frame, (nw, nh), interpolation=interp)
    ih, iw = input_hw
    px, py = lb.pad
    if (nw, nh) != (iw, ih):
        frame = cv2.copyMakeBorder(frame, py, ih - nh - py, px, iw - nw - px, cv2.BORDER_CONSTANT,
                                   value=(PAD_VALUE,) * 3)
    return frame, lb


def to_input(image: np.ndarray) -> np.ndarray:
    """An (h, w, 3) uint8 image → the network input (1, 3, h, w) float32 in [0, 1], channels as given."""
    h, w, _ = image.shape
    out = np.empty((1, 3, h, w), dtype=np.float32)
    # One pass from HWC uint8 into contiguous CHW float32, no intermediate copies.
    np.multiply(image.transpose(2, 0, 1), np.float32(1 / 255), out=out[0])
    return out


def preprocess(frame_rgb: np.ndarray, input_hw: tuple[int, int] = DEFAULT_INPUT_HW) -> tuple[np.ndarray, Letterbox]:
    """An RGB frame → (network input, letterbox mapping). yolov5 trains on RGB, so channels stay in that order."""
    image, lb = letterbox(frame_rgb, input_hw)
    return to_input(image), lb


def xywh_to_xyxy(b: np.ndarray) -> np.ndarray:
    out = np.empty_like(b)
    half = b[:, 2:4] / 2
    out[:, :2] = b[:, :2] - half
    out[:, 2:] = b[:, :2] + half
    return out


def nms(boxes: np.ndarray, scores: np.ndarray, iou_thres: float, max_det: int = MAX_DET) -> np.ndarray:
    """Greedy NMS: indices of kept boxes, best first; a box goes if its IoU with a kept one exceeds iou_thres."""
    order = np.argsort(-scores, kind="stable")
    x1, y1, x2, y2 = (np.ascontiguousarray(c) for c in boxes[order].astype(np.float32).T)
    area = (x2 - x1) * (y2 - y1)
    alive = np.ones(len(order), dtype=bool)
    keep: list[int] = []
    for i in range(len(order)):
        if not alive[i]:
            continue
        keep.append(i)
        if len(keep) == max_det:
            break
        # Only the boxes after i (lower scores) can still be suppressed by it: slices, no gathers.
        rest = slice(i + 1, None)
        w = np.minimum(x2[i], x2[rest]) - np.maximum(x1[i], x1[rest])
        h = np.minimum(y2[i], y2[rest]) - np.maximum(y1[i], y1[rest])
        inter = np.maximum(w, 0) * np.maximum(h, 0)
        # IoU > t without the division: inter > t·union; a 0/0 pair (two empty boxes) counts as no overlap.
        alive[rest] &= inter <= iou_thres * (area[i] + area[rest] - inter)
    return order[keep]


def postprocess(pred: np.ndarray, conf_thres: float = CONF_THRES, iou_thres: float = IOU_THRES,
                max_det: int = MAX_DET) -> np.ndarray:
    """One image's decoded output (N, 5 + nc) → (k, 6) x1 y1 x2 y2 conf cls in input pixels, best first."""
    pred = pred[pred[:, 4] > conf_thres]  # objectness bounds confidence: the cheap cut first
    scores = pred[:, 5:] * pred[:, 4:5]
    cls = scores.argmax(1)
    conf = scores[np.arange(len(cls)), cls]
    ok = conf > conf_thres
    pred, cls, conf = pred[ok], cls[ok], conf[ok]
    if len(conf) > MAX_NMS:
        top = np.argsort(-conf, kind="stable")[:MAX_NMS]
        pred, cls, conf = pred[top], cls[top], conf[top]
    boxes = xywh_to_xyxy(pred[:, :4])
    keep = nms(boxes + (cls * MAX_WH)[:, None], conf, iou_thres, max_det)
    return np.concatenate((boxes[keep], conf[keep, None], cls[keep, None]), 1).astype(np.float32, copy=False)
