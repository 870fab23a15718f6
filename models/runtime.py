"""Backends that run the network, and the ONNX export they share.

Every backend takes the (1, 3, h, w) float32 input of models.processing.preprocess at its fixed input shape and
returns the decoded predictions (1, N, 5 + nc) float32 in input pixels: the Detect decode is inside the
network and inside the exported ONNX graph, so pre- and postprocessing are the same Python code for all.

- TorchBackend: our DetectionModel on CPU, or CUDA with fp16 weights and input.
- OnnxBackend: onnxruntime with the best provider present: TensorRT (fp16, engine cached on disk, so only the
  first start of a new model or GPU builds it) → CUDA → CPU.
"""

from __future__ import annotations

import copy
import inspect
import json
import tempfile
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from app.files import save_atomic
from models import weights
from models.weights import ModelMeta
from models.yolo import DetectionModel

PROVIDERS = ("TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider")
DEFAULT_OPSET = 17  # what JetPack 6's TensorRT 8.6/10 parse; Resize and the decode need ≥ 11


class Backend(Protocol):
    name: str
    names: list[str]
    input_hw: tuple[int, int]
    petiole_sight: float  # m (models.weights.ModelMeta)

    def __call__(self, x: np.ndarray) -> np.ndarray: ...


class TorchBackend:
    def __init__(self, model: DetectionModel, meta: ModelMeta, device: str = "cpu", half: bool = False) -> None:
        self.device = torch.device(device)
        if half and self.device.type != "cuda":
            raise ValueError("fp16 needs a CUDA device")
        self.half = half
        # A copy: moving and halving it leaves the caller's fp32 model as it was.
        self.model = copy.deepcopy(model).to(self.device).eval()
        if half:
            self.model.half()
        self.names = meta.names
        self.input_hw = meta.input_hw
        self.petiole_sight = meta.petiole_sight
        self.name = f"torch:{self.device}{':fp16' if half else ''}"

    def __call__(self, x: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            t = torch.from_numpy(x).to(self.device)
            y = self.model(t.half() if self.half else t)
            return y.float().cpu().numpy()


class OnnxBackend:
    def __init__(self, path: str | Path, providers: Sequence[str] | None = None,
                 trt_cache_dir: str | Path | None = None) -> None:
        import onnxruntime as ort

        path = Path(path)
        available = ort.get_available_providers()
        chosen = list(providers) if providers is not None else [p for p in PROVIDERS if p in available]
        missing = [p for p in chosen if p not in available]
        if missing:
            raise ValueError(f"onnxruntime here has no {', '.join(missing)} (it has {', '.join(available)})")
        cache = Path(trt_cache_dir) if trt_cache_dir is not None else path.with_suffix(".trt-cache")
        trt = {"trt_fp16_enable": True, "trt_engine_cache_enable": True, "trt_engine_cache_path": str(cache)}
        self.session = ort.InferenceSession(
            str(path), providers=[(p, trt) if p == "TensorrtExecutionProvider" else p for p in chosen])
        self.input_name = self.session.get_inputs()[0].name
        props = self.session.get_modelmeta().custom_metadata_map
        try:
            self.names = json.loads(props["names"])
            self.input_hw = tuple(json.loads(props["input_hw"]))
            self.petiole_sight = float(props.get("petiole_sight", 0.0))
        except (KeyError, ValueError):
            raise ValueError(f"{path}: no detector metadata: not exported by `python -m models export`") from None
        self.name = f"onnxruntime:{self.session.get_providers()[0]}"

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return self.session.run(None, {self.input_name: x})[0]


def export_onnx(model: DetectionModel, meta: ModelMeta, path: str | Path, opset: int = DEFAULT_OPSET) -> None:
    """Write model as ONNX for meta.input_hw (fixed shape, batch 1), decode included, metadata attached."""
    import onnx

    path = Path(path)
    model = copy.deepcopy(model).float().cpu().eval()
    x = torch.zeros(1, 3, *meta.input_hw)
    # The TorchScript exporter needs no extra package (the dynamo one needs onnxscript); torch ≥ 2.9 makes dynamo
    # the default and warns about the legacy path, older torch (the Jetson's) has no such argument.
    legacy: dict[str, Any] = {"dynamo": False} if "dynamo" in inspect.signature(torch.onnx.export).parameters else {}
    with tempfile.TemporaryDirectory() as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        raw = Path(tmp) / "model.onnx"  # the exporter writes in place: the named file is written once, whole
        torch.onnx.export(model, (x,), str(raw), input_names=["images"], output_names=["output0"],
                          opset_version=opset, do_constant_folding=True, **legacy)
        proto = onnx.load(str(raw))
    onnx.checker.check_model(proto)
    for key, value in {"names": json.dumps(meta.names), "input_hw": json.dumps(list(meta.input_hw)),
                       "stride": json.dumps(meta.stride), "source": meta.source,
                       "petiole_sight": repr(meta.petiole_sight)}.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    save_atomic(path, lambda t: onnx.save(proto, t))


def open_backend(path: str | Path, *, device: str = "cpu", half: bool = False,
                 providers: Sequence[str] | None = None) -> Backend:
    """An .onnx file → OnnxBackend(providers); our weights file → TorchBackend(device, half)."""
    if Path(path).suffix == ".onnx":
        return OnnxBackend(path, providers)
    model, meta = weights.load(path)
    return TorchBackend(model, meta, device, half)
