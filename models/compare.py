"""python -m models compare: two weights side by side on one labelled split, and a gate before new weights go
on the cell: exit 1 when B is worse than A beyond the margins on any figure.

The figures are models.val's, per class: mAP@0.5, mAP@0.5:0.95, precision and recall (at the best F1), and
the median petiole centre error in pixels. B is worse where one of its fractions is below A's by more than
--margin, or its centre error above A's by more than --margin-px (or it finds no petiole centre where A does).
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Sequence

from models import weights
from models.data import DatasetError, read_spec, scan
from models.val import evaluate

FIGURES = (("map50", "mAP@.5"), ("map50_95", "mAP@.5:.95"), ("precision", "P"), ("recall", "R"))
ERROR = "petiole_center_err_px_median"


def worse(a: dict, b: dict, margin: float, margin_px: float) -> list[str]:
    """Each figure on which b falls behind a beyond the margins, in words."""
    out = []
    for cls, fa in a["classes"].items():
        fb = b["classes"][cls]
        for key, label in FIGURES:
            if fb[key] < fa[key] - margin:
                out.append(f"{cls} {label} {fb[key]:.3f} < {fa[key]:.3f} − {margin}")
    ea, eb = a[ERROR], b[ERROR]
    if ea is not None and (eb is None or eb > ea + margin_px):
        out.append(f"petiole centre error {'none found' if eb is None else f'{eb:.2f} px'} > {ea:.2f} + "
                   f"{margin_px} px")
    return out


def table(a: dict, b: dict, name_a: str, name_b: str) -> str:
    lines = [f"{'class':<10} {'figure':<11} {'A':>7} {'B':>7} {'B − A':>7}"]
    for cls, fa in a["classes"].items():
        for key, label in FIGURES:
            va, vb = fa[key], b["classes"][cls][key]
            lines.append(f"{cls:<10} {label:<11} {va:7.3f} {vb:7.3f} {vb - va:+7.3f}")
    ea, eb = a[ERROR], b[ERROR]
    fmt = lambda v: "   none" if v is None else f"{v:7.2f}"  # noqa: E731
    diff = "" if ea is None or eb is None else f"{eb - ea:+7.2f}"
    lines.append(f"{'petiole':<10} {'centre px':<11} {fmt(ea)} {fmt(eb)} {diff:>7}")
    lines.append(f"A = {name_a}\nB = {name_b}\n({a['images']} images)")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="models compare")
    p.add_argument("--data", required=True, help="data.yaml of the labelled frames to judge on")
    p.add_argument("--weights", nargs=2, required=True, metavar=("A", "B"), help="the weights now, the candidate")
    p.add_argument("--split", choices=("val", "train", "all"), default="val")
    p.add_argument("--margin", type=float, default=0.02, help="fractions: how much lower B may be (default 0.02)")
    p.add_argument("--margin-px", type=float, default=0.5, help="how much larger B's centre error may be (px)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    for name, v in (("--margin", args.margin), ("--margin-px", args.margin_px)):
        if not math.isfinite(v) or v < 0:
            p.error(f"{name} must be a number ≥ 0, got {v}")
    spec = read_spec(args.data)
    folders = {"val": spec.val, "train": spec.train, "all": spec.train + spec.val}[args.split]
    items = scan(folders, len(spec.names))
    res = []
    for path in args.weights:
        model, meta = weights.load(path)
        if meta.names != spec.names:
            raise DatasetError(f"{path}: classes {meta.names}, the data set has {spec.names}")
        res.append(evaluate(model, items, meta.names, meta.input_hw, progress=not args.json))
    a, b = res
    why = worse(a, b, args.margin, args.margin_px)
    if args.json:
        keys = ("classes", ERROR, "map50", "map50_95", "images")
        print(json.dumps({"A": {"weights": args.weights[0], **{k: a[k] for k in keys}},
                          "B": {"weights": args.weights[1], **{k: b[k] for k in keys}},
                          "margin": args.margin, "margin_px": args.margin_px, "b_worse": why}))
    else:
        print(table(a, b, *args.weights))
        print("B is worse than A: " + "; ".join(why) if why else
              f"B is no worse than A (margins {args.margin}, {args.margin_px} px)")
    return 1 if why else 0
