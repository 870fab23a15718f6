"""python -m models val: precision, recall, mAP@0.5 and mAP@0.5:0.95 (COCO-style, 101-point) per class on a
YOLO-format split, a PR-curve picture, and the median pixel error of petiole box centres against truth.

Images run through the detector's own preprocessing and postprocessing (letterbox to the model's input
shape, NMS), as yolov5's val.py does with conf 0.001 and IoU 0.6; P and R are read at the confidence of
the best F1, like yolov5 reports them. The petiole error uses the synthetic set's truth.json where it is
(the projected petiole point), else the labelled box centres, and detections at the cell's threshold.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import torch

from app.files import save_figure
from models import processing, weights
from models.data import Item, read_spec, scan
from models.yolo import DetectionModel

IOUS = np.linspace(0.5, 0.95, 10)
DEFAULT_WEIGHTS = Path(__file__).with_name("weights") / "detector.pt"


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    tl = np.maximum(a[:, None, :2], b[None, :, :2])
    br = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(br - tl, 0, None), axis=2)
    area_a = np.prod(a[:, 2:] - a[:, :2], axis=1)
    area_b = np.prod(b[:, 2:] - b[:, :2], axis=1)
    return inter / (area_a[:, None] + area_b[None, :] - inter + 1e-9)


def match(det: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """(n_det, 10) true-positive flags at each IoU threshold; det (x1 y1 x2 y2 conf cls), gt (cls x1 y1 x2 y2)."""
    tp = np.zeros((len(det), len(IOUS)), dtype=bool)
    if not len(det) or not len(gt):
        return tp
    iou = box_iou(gt[:, 1:5], det[:, :4])
    same = gt[:, :1] == det[None, :, 5]
    for k, t in enumerate(IOUS):
        cand = np.argwhere((iou >= t) & same)
        if not len(cand):
            continue
        cand = cand[np.argsort(-iou[cand[:, 0], cand[:, 1]], kind="stable")]
        # Each detection and each ground truth once, best IoU first (yolov5's matching).
        _, first_d = np.unique(cand[:, 1], return_index=True)
        cand = cand[np.sort(first_d)]
        cand = cand[np.argsort(-iou[cand[:, 0], cand[:, 1]], kind="stable")]
        _, first_g = np.unique(cand[:, 0], return_index=True)
        tp[cand[first_g, 1], k] = True
    return tp


def average_precision(recall: np.ndarray, precision: np.ndarray) -> float:
    r = np.concatenate(([0.0], recall, [1.0]))
    p = np.concatenate(([1.0], precision, [0.0]))
    p = np.flip(np.maximum.accumulate(np.flip(p)))
    x = np.linspace(0, 1, 101)
    return float(np.trapezoid(np.interp(x, r, p), x))


def per_class(tp: np.ndarray, conf: np.ndarray, pred_cls: np.ndarray, gt_cls: np.ndarray, nc: int) -> dict:
    order = np.argsort(-conf, kind="stable")
    tp, conf, pred_cls = tp[order], conf[order], pred_cls[order]
    out = {}
    px = np.linspace(0, 1, 1000)
    for c in range(nc):
        m = pred_cls == c
        n_gt = int((gt_cls == c).sum())
        if not n_gt:
            out[c] = {"map50": 0.0, "map50_95": 0.0, "precision": 0.0, "recall": 0.0, "n": 0, "curve": None}
            continue
        tpc = np.cumsum(tp[m], axis=0)
        fpc = np.cumsum(~tp[m], axis=0)
        recall = tpc / n_gt
        precision = tpc / np.maximum(tpc + fpc, 1)
        aps = [average_precision(recall[:, k], precision[:, k]) for k in range(len(IOUS))] if m.any() else [0.0] * 10
        if m.any():
            # P and R as functions of the confidence threshold, read at the best F1.
            p_c = np.interp(-px, -conf[m], precision[:, 0], left=1)
            r_c = np.interp(-px, -conf[m], recall[:, 0], left=0)
            f1 = 2 * p_c * r_c / (p_c + r_c + 1e-16)
            best = int(f1.argmax())
            p_at, r_at = float(p_c[best]), float(r_c[best])
            curve = (recall[:, 0], precision[:, 0])
        else:
            p_at = r_at = 0.0
            curve = None
        out[c] = {"map50": aps[0], "map50_95": float(np.mean(aps)), "precision": p_at, "recall": r_at,
                  "n": n_gt, "curve": curve}
    return out


def _gt_frame(item: Item, w: int, h: int) -> np.ndarray:
    lab = item.labels
    return np.stack([lab[:, 0], (lab[:, 1] - lab[:, 3] / 2) * w, (lab[:, 2] - lab[:, 4] / 2) * h,
                     (lab[:, 1] + lab[:, 3] / 2) * w, (lab[:, 2] + lab[:, 4] / 2) * h], 1).reshape(-1, 5)


def _truth_points(item: Item) -> list[tuple[float, float]] | None:
    truth = item.image.parents[2] / "truth.json"
    if not truth.is_file():
        return None
    if not hasattr(_truth_points, "cache") or _truth_points.cache[0] != truth:
        _truth_points.cache = (truth, json.loads(truth.read_text())["images"])
    key = f"{item.image.parent.name}/{item.image.stem}"
    rows = _truth_points.cache[1].get(key)
    return None if rows is None else [tuple(r["petiole_px"]) for r in rows]


def evaluate(model: DetectionModel, items: list[Item], names: list[str], input_hw: tuple[int, int] | None = None,
             plot: str | None = None, progress: bool = False) -> dict:
    """Figures of the model on items; model is left in the mode it came in."""
    input_hw = input_hw or processing.DEFAULT_INPUT_HW
    was_training = model.training
    model.eval()
    dev = next(model.parameters()).device
    tps, confs, pcls, gcls, errors = [], [], [], [], []
    with torch.no_grad():
        for n, item in enumerate(items):
            bgr = cv2.imread(str(item.image), cv2.IMREAD_COLOR)
            rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            x, lb = processing.preprocess(rgb, input_hw)
            pred = model(torch.from_numpy(x).to(dev))[0].float().cpu().numpy()
            det = processing.postprocess(pred, conf_thres=0.001, iou_thres=0.6)
            det[:, :4] = lb.boxes_to_frame(det[:, :4])
            gt = _gt_frame(item, rgb.shape[1], rgb.shape[0])
            tps.append(match(det, gt))
            confs.append(det[:, 4])
            pcls.append(det[:, 5])
            gcls.append(gt[:, 0])
            points = _truth_points(item)
            if points is None:
                points = [((g[1] + g[3]) / 2, (g[2] + g[4]) / 2) for g in gt if g[0] == 0]
            cell = det[(det[:, 5] == 0) & (det[:, 4] >= processing.CONF_THRES)]
            centres = (cell[:, :2] + cell[:, 2:4]) / 2
            for u, v in points:
                if len(centres):
                    d = np.hypot(centres[:, 0] - u, centres[:, 1] - v)
                    if d.min() < 20:
                        errors.append(float(d.min()))
            if progress:
                sys.stderr.write(f"\rval {n + 1}/{len(items)}")
        if progress:
            sys.stderr.write("\n")
    model.train(was_training)
    stats = per_class(np.concatenate(tps), np.concatenate(confs), np.concatenate(pcls), np.concatenate(gcls),
                      len(names))
    if plot:
        _plot(plot, stats, names)
    classes = {names[c]: {k: s[k] for k in ("map50", "map50_95", "precision", "recall")} for c, s in stats.items()}
    return {"classes": classes,
            "map50": float(np.mean([s["map50"] for s in classes.values()])),
            "map50_95": float(np.mean([s["map50_95"] for s in classes.values()])),
            "petiole_center_err_px_median": float(np.median(errors)) if errors else None,
            "images": len(items)}


def _plot(path: str, stats: dict, names: list[str]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 5), constrained_layout=True)
    for c, s in stats.items():
        if s["curve"] is not None:
            ax.plot(s["curve"][0], s["curve"][1], label=f"{names[c]} AP@0.5 {s['map50']:.3f}")
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.legend(loc="lower left")
    ax.set_title("precision–recall at IoU 0.5")
    save_figure(path, fig)
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="models val")
    p.add_argument("--weights", default=str(DEFAULT_WEIGHTS))
    p.add_argument("--data", required=True)
    p.add_argument("--split", choices=("val", "train"), default="val")
    p.add_argument("--plot", help="PR curve picture (PNG)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    spec = read_spec(args.data)
    model, meta = weights.load(args.weights)
    if meta.names != spec.names:
        raise ValueError(f"{args.weights}: classes {meta.names}, the data set has {spec.names}")
    items = scan(spec.val if args.split == "val" else spec.train, len(spec.names))
    res = evaluate(model, items, meta.names, meta.input_hw, args.plot, progress=not args.json)
    if args.json:
        keys = ("classes", "petiole_center_err_px_median", "map50", "map50_95", "images")
        print(json.dumps({k: res[k] for k in keys}))
    else:
        print(f"{'class':<10} {'P':>6} {'R':>6} {'mAP@.5':>7} {'mAP@.5:.95':>10}")
        for n, s in res["classes"].items():
            print(f"{n:<10} {s['precision']:6.3f} {s['recall']:6.3f} {s['map50']:7.3f} {s['map50_95']:10.3f}")
        print(f"median petiole centre error: {res['petiole_center_err_px_median']} px ({res['images']} images)")
    return 0
