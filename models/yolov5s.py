"""YOLOv5s as ultralytics/yolov5 v6.0+ describes it in models/yolov5s.yaml, written as a Python structure.

Each layer row is [from, number, module, args] exactly as in the yaml: `from` is -1 (the previous layer) or
layer indices, `number` is the repeat count before depth_multiple, channel counts are before width_multiple.
The strings "nc" and "anchors" in the Detect row stand for the top-level keys, as yolov5 writes them.
The layer indices in the comments are the ones the state-dict names carry (`model.24.m.0.weight`).
"""

from __future__ import annotations

import copy
from typing import Any

# Anchor (w, h) pairs in input pixels for P3/8, P4/16, P5/32.
ANCHORS = [
    [10, 13, 16, 30, 33, 23],
    [30, 61, 62, 45, 59, 119],
    [116, 90, 156, 198, 373, 326],
]

YOLOV5S: dict[str, Any] = {
    "nc": 80,
    "depth_multiple": 0.33,
    "width_multiple": 0.50,
    "anchors": ANCHORS,
    "backbone": [
        [-1, 1, "Conv", [64, 6, 2, 2]],  # 0-P1/2, the 6×6 stem that replaced Focus in v6.0
        [-1, 1, "Conv", [128, 3, 2]],  # 1-P2/4
        [-1, 3, "C3", [128]],
        [-1, 1, "Conv", [256, 3, 2]],  # 3-P3/8
        [-1, 6, "C3", [256]],
        [-1, 1, "Conv", [512, 3, 2]],  # 5-P4/16
        [-1, 9, "C3", [512]],
        [-1, 1, "Conv", [1024, 3, 2]],  # 7-P5/32
        [-1, 3, "C3", [1024]],
        [-1, 1, "SPPF", [1024, 5]],  # 9
    ],
    "head": [
        [-1, 1, "Conv", [512, 1, 1]],
        [-1, 1, "nn.Upsample", [None, 2, "nearest"]],
        [[-1, 6], 1, "Concat", [1]],  # cat backbone P4
        [-1, 3, "C3", [512, False]],  # 13
        [-1, 1, "Conv", [256, 1, 1]],
        [-1, 1, "nn.Upsample", [None, 2, "nearest"]],
        [[-1, 4], 1, "Concat", [1]],  # cat backbone P3
        [-1, 3, "C3", [256, False]],  # 17 (P3/8-small)
        [-1, 1, "Conv", [256, 3, 2]],
        [[-1, 14], 1, "Concat", [1]],  # cat head P4
        [-1, 3, "C3", [512, False]],  # 20 (P4/16-medium)
        [-1, 1, "Conv", [512, 3, 2]],
        [[-1, 10], 1, "Concat", [1]],  # cat head P5
        [-1, 3, "C3", [1024, False]],  # 23 (P5/32-large)
        [[17, 20, 23], 1, "Detect", ["nc", "anchors"]],  # 24 Detect(P3, P4, P5)
    ],
}

# The product's classes; training (next issue) may extend the list, the config's nc follows it.
CLASS_NAMES = ["petiole", "stem_end"]


def yolov5s(nc: int = len(CLASS_NAMES)) -> dict[str, Any]:
    """A fresh copy of the yolov5s config with nc classes (callers may edit it without touching the template)."""
    if nc < 1:
        raise ValueError(f"nc must be ≥ 1, got {nc}")
    cfg = copy.deepcopy(YOLOV5S)
    cfg["nc"] = nc
    return cfg
