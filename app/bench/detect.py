"""python -m app bench detect: the detector's forward through torch and onnxruntime on this CPU, and the shared
pre- and postprocessing around it.

No trained weights exist yet: the network is yolov5s with the product's 2 classes, random-initialised with a
fixed seed ("weights": "random"); timings do not depend on the weight values. A random network passes almost
no box through the confidence threshold, so the postprocessing is also timed on its output with rows made to
pass: postprocess_dense_ms, a crowded belt as a trained network sees it (40 objects, 25 overlapping candidates
each, as neighbouring cells and anchors fire on one object), and postprocess_worst_ms, 1000 disjoint
candidates, where greedy NMS keeps max_det = 300 boxes (no real frame of the cell looks like that).

Keys: torch_ms, onnxruntime_ms (median forward, batch 1, the default input shape, default threads),
preprocess_ms (letterbox of a 1280×1024 frame + input tensor), postprocess_ms (confidence = objectness ×
class, class-aware NMS, boxes to frame pixels; the sigmoid/grid decode is inside the forward of both backends),
postprocess_dense_ms, postprocess_worst_ms, pre_post_fraction_torch / _onnxruntime ((pre + dense post) /
forward of that backend; target ≤ 0.10), params, gflops (at 640×640, yolov5's convention), gflops_input (at
the input shape), onnx_max_abs_diff (torch vs onnxruntime outputs, input pixels and probabilities).
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from models import processing, weights
from models.runtime import OnnxBackend, TorchBackend, export_onnx
from models.yolo import DetectionModel, count_params, gflops
from models.yolov5s import CLASS_NAMES, yolov5s


def _scene(pred: np.ndarray, input_hw: tuple[int, int], rng: np.random.Generator, objects: int,
           per_object: int) -> np.ndarray:
    """pred with objects × per_object of its rows made confident candidates, jittered around each object's box."""
    out = pred.copy()
    ih, iw = input_hw
    centre = rng.uniform((40, 40), (iw - 40, ih - 40), (objects, 2))
    size = rng.uniform(20, 80, (objects, 2))
    which = np.repeat(np.arange(objects), per_object)
    rows = rng.choice(len(out), len(which), replace=False)
    out[rows, 0:2] = centre[which] + rng.normal(0, 3, (len(which), 2))
    out[rows, 2:4] = size[which] * rng.uniform(0.9, 1.1, (len(which), 2))
    out[rows, 4] = rng.uniform(0.5, 1.0, len(which))
    out[rows, 5:] = 0.05
    out[rows, 5 + rng.integers(0, out.shape[1] - 5, objects)[which]] = 0.9
    return out


def _median_ms(fn: Callable[[], object], runs: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3


def main(argv: list[str], config_path: str | None = None) -> int:
    """config_path is accepted for the bench interface; the detector has no cell configuration section yet."""
    p = argparse.ArgumentParser(prog="app bench detect")
    p.add_argument("--runs", type=int, default=30, help="timed forwards per backend (≥ 20)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    runs = max(args.runs, 20)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)

    model = DetectionModel(yolov5s(len(CLASS_NAMES))).eval()
    meta = weights.meta_of(model, CLASS_NAMES, processing.DEFAULT_INPUT_HW, "random")
    with tempfile.TemporaryDirectory() as tmp:
        onnx_path = Path(tmp) / "detector.onnx"
        export_onnx(model, meta, onnx_path)
        ort = OnnxBackend(onnx_path, ["CPUExecutionProvider"])
    tb = TorchBackend(model, meta)

    frame = rng.integers(0, 256, (1024, 1280, 3), dtype=np.uint8)
    x, lb = processing.preprocess(frame, meta.input_hw)
    out_torch, out_ort = tb(x), ort(x)
    diff = float(np.abs(out_torch - out_ort).max())

    torch_ms = _median_ms(lambda: tb(x), runs)
    ort_ms = _median_ms(lambda: ort(x), runs)
    pre_ms = _median_ms(lambda: processing.preprocess(frame, meta.input_hw), runs * 5)

    def post(pred: np.ndarray) -> np.ndarray:
        return lb.boxes_to_frame(processing.postprocess(pred)[:, :4])

    pred = out_ort[0]
    dense = _scene(pred, meta.input_hw, rng, 40, 25)
    worst = _scene(pred, meta.input_hw, rng, 1000, 1)
    post_ms = _median_ms(lambda: post(pred), runs * 5)
    dense_ms = _median_ms(lambda: post(dense), runs * 5)
    worst_ms = _median_ms(lambda: post(worst), runs * 5)

    print(json.dumps({
        "torch_ms": round(torch_ms, 2), "onnxruntime_ms": round(ort_ms, 2),
        "preprocess_ms": round(pre_ms, 3), "postprocess_ms": round(post_ms, 3),
        "postprocess_dense_ms": round(dense_ms, 3), "dense_kept": len(processing.postprocess(dense)),
        "postprocess_worst_ms": round(worst_ms, 3), "worst_kept": len(processing.postprocess(worst)),
        "pre_post_fraction_torch": round((pre_ms + dense_ms) / torch_ms, 4),
        "pre_post_fraction_onnxruntime": round((pre_ms + dense_ms) / ort_ms, 4),
        "params": count_params(model), "gflops": round(gflops(model), 2),
        "gflops_input": round(gflops(model, meta.input_hw), 2), "onnx_max_abs_diff": diff,
        "weights": "random", "nc": model.nc, "input_hw": list(meta.input_hw), "frame_wh": [1280, 1024],
        "runs": runs, "torch_threads": torch.get_num_threads(), "onnx_provider": ort.name,
    }))
    return 0
