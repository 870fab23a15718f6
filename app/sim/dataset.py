"""python -m app sim dataset: a YOLO-format data set of rendered frames, readable by labelImg and by
yolov5's own tools, with the registered depth images and the ground truth beside it.

DIR/images/{train,val}/NNNNNN.jpg, DIR/labels/{train,val}/NNNNNN.txt ("class cx cy w h", normalised),
DIR/depth/{train,val}/NNNNNN.png (uint16 mm), DIR/truth.json, DIR/data.yaml; split 8 : 2.
"""

from __future__ import annotations

import json
import sys
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np
import yaml

from app import calibration
from app.config import CellConfig
from app.sim import cuttings, render, scenes

CLASSES = ("petiole", "stem_end")


def label_lines(truths: list[render.Truth], width: int, height: int) -> list[str]:
    lines = []
    for t in truths:
        for cls, (x1, y1, x2, y2) in enumerate((t.petiole_box, t.stem_end_box)):
            if x2 - x1 < 2 or y2 - y1 < 2:
                continue
            lines.append(f"{cls} {(x1 + x2) / 2 / width:.6f} {(y1 + y2) / 2 / height:.6f} "
                         f"{(x2 - x1) / width:.6f} {(y2 - y1) / height:.6f}")
    return lines


def write(out: Path, n: int, seed: int, cfg: CellConfig, disordered: bool = False,
          camera: calibration.CameraInfo | None = None, handeye: calibration.HandEye | None = None,
          progress: bool = True, variety: cuttings.Variety = cuttings.PAPER) -> dict:
    """Render n frames of `variety`'s cuttings into `out`; returns the summary also written as truth.json's
    header."""
    if n < 1:
        raise ValueError("n must be at least 1")
    camera = camera or calibration.load_camera()
    handeye = handeye or calibration.load_handeye()
    rng = np.random.default_rng(seed)
    rend = render.Renderer(camera, handeye.T_base_camera, cfg.belt.height, seed=seed)
    # Scenes are laid where the optical axis meets the belt; the span keeps petioles well inside the image.
    t, axis = handeye.T_base_camera[:3, 3], handeye.T_base_camera[:3, 2]
    view_x, view_y = (t + axis * (cfg.belt.height - t[2]) / axis[2])[:2]
    span = (0.6 * camera.width / camera.K[0, 0] * 0.85, 0.14 if not disordered else 0.30)
    n_val = max(1, n // 5) if n >= 2 else 0
    truth: dict = {"classes": list(CLASSES), "seed": seed, "disordered": disordered, "variety": asdict(variety),
                   "images": {}}
    for split in ("train", "val"):
        for sub in ("images", "labels", "depth"):
            (out / sub / split).mkdir(parents=True, exist_ok=True)
    for i in range(n):
        split = "val" if i >= n - n_val else "train"
        placed = scenes.scene(rng, (float(view_x), float(view_y)), span, disordered, variety=variety)
        frame, truths = rend.render(placed, rng, belt_offset=float(rng.uniform(0, 1)),
                                    look=render.Look.random(rng))
        name = f"{i:06d}"
        cv2.imwrite(str(out / "images" / split / f"{name}.jpg"), cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR),
                    [cv2.IMWRITE_JPEG_QUALITY, 95])
        cv2.imwrite(str(out / "depth" / split / f"{name}.png"), frame.depth)
        lines = label_lines(truths, camera.width, camera.height)
        (out / "labels" / split / f"{name}.txt").write_text("\n".join(lines) + ("\n" if lines else ""))
        truth["images"][f"{split}/{name}"] = [asdict(t) for t in truths]
        if progress:
            sys.stderr.write(f"\rrendering {i + 1}/{n}")
            sys.stderr.flush()
    if progress:
        sys.stderr.write("\n")
    (out / "truth.json").write_text(json.dumps(truth))
    data = {"path": str(out.resolve()), "train": "images/train", "val": "images/val", "nc": len(CLASSES),
            "names": list(CLASSES)}
    (out / "data.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    return {"images": n, "train": n - n_val, "val": n_val}
