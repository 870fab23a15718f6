"""Our weights file: the network's tensors plus JSON metadata, loaded without running pickled code.

The file is torch's zip format written by torch.save of a plain dict
{"format": FORMAT, "meta": <JSON text>, "state_dict": {name: fp32 tensor}} and read back with
torch.load(weights_only=True), whose unpickler builds only tensors and plain containers and refuses any other
global. So a weights file from anywhere can be loaded safely: it cannot run code. (.safetensors would give the
same guarantee but adds a dependency; .npz would lose the dtype of integer buffers and torch's zero-copy load.)

The metadata is everything needed to rebuild and run the network: the yolov5 config (models/yolov5s.py layout,
with the anchors actually trained), the class names, the input shape (h, w) every backend letterboxes to, the
strides and where the weights came from ("random", "yolov5 checkpoint best.pt", …).
"""

from __future__ import annotations

import json
import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from app.errors import CellError
from models.yolo import DetectionModel

FORMAT = "cuttage-detector-weights/1"


class WeightsError(CellError, ValueError):
    """A weights file that cannot be used; the message names the file and why."""


@dataclass(frozen=True)
class ModelMeta:
    cfg: dict[str, Any]
    names: list[str]
    input_hw: tuple[int, int]
    stride: list[int]
    source: str
    # m above the stem's axis that the petiole boxes' centres look at (app.perception.localize): the labels mark
    # the axis, but a convolutional detector centres on the petiole as it appears, and cannot learn the parallax
    # that sets the two apart, for it grows with the place in the image. 0 where not measured.
    petiole_sight: float = 0.0

    def to_json(self) -> str:
        return json.dumps({"cfg": self.cfg, "names": self.names, "input_hw": list(self.input_hw),
                           "stride": self.stride, "source": self.source, "petiole_sight": self.petiole_sight})

    @classmethod
    def from_json(cls, text: str) -> ModelMeta:
        d = json.loads(text)
        sight = d.get("petiole_sight", 0.0)
        if isinstance(sight, bool) or not isinstance(sight, (int, float)) or not 0.0 <= sight <= MAX_SIGHT:
            raise ValueError(f"petiole_sight {sight!r} outside 0..{MAX_SIGHT} m")
        return cls(cfg=d["cfg"], names=list(d["names"]), input_hw=(int(d["input_hw"][0]), int(d["input_hw"][1])),
                   stride=[int(s) for s in d["stride"]], source=str(d["source"]), petiole_sight=float(sight))


# What a file's metadata may ask the loader to build, checked before anything is allocated: yolov5x is 1.33 deep
# and 1.25 wide with 1,024 channels at most before the width multiple; a hostile file asking for more would
# allocate gigabytes first.
MAX_MULTIPLE, MAX_CHANNELS, MAX_REPEATS, MAX_LAYERS, MAX_CLASSES = 2.0, 2048, 32, 64, 1000
MAX_SIGHT = 0.01  # m: a petiole's leaves lie within a centimetre of its stem


def check_cfg(cfg: object) -> None:
    """ValueError unless the network config is of a size the loader may build (a bound, not a validation)."""
    if not isinstance(cfg, dict):
        raise ValueError("the network config is not a mapping")
    for key in ("depth_multiple", "width_multiple"):
        v = cfg.get(key, 1.0)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v <= MAX_MULTIPLE:
            raise ValueError(f"{key} {v!r} outside (0, {MAX_MULTIPLE}]")
    nc = cfg.get("nc")
    if isinstance(nc, bool) or not isinstance(nc, int) or not 1 <= nc <= MAX_CLASSES:
        raise ValueError(f"nc {nc!r} outside 1..{MAX_CLASSES}")
    layers = [*cfg.get("backbone", []), *cfg.get("head", [])]
    if len(layers) > MAX_LAYERS:
        raise ValueError(f"{len(layers)} layers, more than {MAX_LAYERS}")
    for i, row in enumerate(layers):
        if not isinstance(row, (list, tuple)) or len(row) != 4 or not isinstance(row[3], (list, tuple)):
            raise ValueError(f"layer {i} is not [from, number, module, args]")
        n, args = row[1], row[3]
        if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= MAX_REPEATS:
            raise ValueError(f"layer {i}: repeat {n!r} outside 1..{MAX_REPEATS}")
        big = [a for a in args if isinstance(a, int) and not isinstance(a, bool) and abs(a) > MAX_CHANNELS]
        if big:
            raise ValueError(f"layer {i}: argument {big[0]} larger than {MAX_CHANNELS}")


def check_input_hw(input_hw: tuple[int, int], max_stride: int) -> tuple[int, int]:
    """input_hw as ints, or ValueError unless both sides are positive multiples of the network's largest stride."""
    h, w = (int(v) for v in input_hw)
    if h <= 0 or w <= 0 or h % max_stride or w % max_stride:
        raise ValueError(f"input shape {h}×{w} (h×w) must be positive multiples of the stride {max_stride}")
    return h, w


def meta_of(model: DetectionModel, names: list[str], input_hw: tuple[int, int], source: str) -> ModelMeta:
    """The metadata of a model; the config's anchors are replaced by the model's own (AutoAnchor may change them)."""
    if len(names) != model.nc:
        raise ValueError(f"{len(names)} class names for a model of {model.nc} classes")
    stride = [int(s) for s in model.stride.tolist()]
    detect = model.model[-1]
    cfg = dict(model.yaml)
    cfg["anchors"] = [[round(v, 4) for v in row] for row in
                      (detect.anchors.float().cpu() * detect.stride.float().cpu().view(-1, 1, 1)).view(detect.nl, -1)
                      .tolist()]
    return ModelMeta(cfg=cfg, names=[str(n) for n in names], input_hw=check_input_hw(input_hw, max(stride)),
                     stride=stride, source=source)


def save(path: str | Path, model: DetectionModel, meta: ModelMeta) -> None:
    """Write model's tensors (fp32, CPU) and meta to path: whole or not at all, so a full disk never leaves a
    truncated weights file in place of a good one."""
    from app.files import save_atomic

    state = {k: (v.float() if v.is_floating_point() else v).detach().cpu().contiguous().clone()
             for k, v in model.state_dict().items()}
    save_atomic(path, lambda tmp: torch.save({"format": FORMAT, "meta": meta.to_json(), "state_dict": state}, tmp))


def load(path: str | Path) -> tuple[DetectionModel, ModelMeta]:
    """The model (eval mode, fp32, CPU) and metadata in a weights file written by save(); never runs pickled code."""
    path = Path(path)
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        # Not torch's message: it suggests weights_only=False, the very thing this format exists to avoid.
        raise WeightsError(f"{path}: not a weights file of ours (the safe loader refused it); a yolov5 checkpoint "
                           "is converted with `python -m models import`") from None
    except (OSError, RuntimeError, EOFError) as e:
        raise WeightsError(f"{path}: cannot read ({e})") from None
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise WeightsError(f"{path}: not a weights file of ours (format {FORMAT!r} expected)")
    try:
        meta = ModelMeta.from_json(blob["meta"])
        check_cfg(meta.cfg)  # before the network is built: a hostile size is refused, not allocated
        model = DetectionModel(meta.cfg)
        model.load_state_dict(blob["state_dict"], strict=True)
        check_input_hw(meta.input_hw, int(model.stride.max()))
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise WeightsError(f"{path}: inconsistent weights file ({str(e).splitlines()[0]})") from None
    if len(meta.names) != model.nc:
        raise WeightsError(f"{path}: {len(meta.names)} class names for {model.nc} classes")
    return model.eval(), meta
