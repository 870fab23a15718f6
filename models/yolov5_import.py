"""Import of checkpoints written by ultralytics/yolov5's train.py, without its code and without running pickles.

A yolov5 `best.pt` is torch's zip format whose data.pkl pickles whole modules (`models.yolo.DetectionModel`,
`models.common.C3`, `torch.nn.modules.conv.Conv2d`, …, fp16 tensors) under 'model' and 'ema'. Loading it with
torch.load would import yolov5's code and let the pickle call any callable it names. Instead, a restricted
unpickler (pickle.Unpickler.find_class) maps only the names such a checkpoint uses to inert stand-ins here:
module classes become _ModuleStub (keeps the pickled __dict__, runs nothing), torch's tensor rebuild functions
become _TensorRef records, storages are read as bytes from the zip. Any other global — os.system, builtins.eval,
a yolov5 module this detector lacks — is refused with CheckpointError naming it, before anything runs.

From the stand-ins come the state dict under yolov5's names (anchors included, as AutoAnchor left them), the
config (`yaml`, which also fixes the strides) and the class names; our DetectionModel is built from the config
and loads the state dict strictly, in fp32.
"""

from __future__ import annotations

import collections
import io
import pickle
import zipfile
from pathlib import Path
from typing import Any, ClassVar

import torch

from app.errors import CellError
from models.yolo import DetectionModel
from models.yolov5s import CLASS_NAMES


class CheckpointError(CellError, ValueError):
    """A checkpoint that is refused or cannot be used; the message names the file and the reason."""


class _ModuleStub:
    """A pickled module of a known class: its __dict__ is kept as data, none of its code exists here."""

    qualname: ClassVar[str] = ""

    def __setstate__(self, state: Any) -> None:
        if not isinstance(state, dict):
            raise TypeError(f"{self.qualname}: pickled state is {type(state).__name__}, not a dict")
        self.state = state


_MODULE_NAMES = (
    "models.yolo.DetectionModel", "models.yolo.Model", "models.yolo.Detect",
    "models.common.Conv", "models.common.Bottleneck", "models.common.C3", "models.common.SPPF",
    "models.common.Concat",
    "torch.nn.modules.conv.Conv2d", "torch.nn.modules.batchnorm.BatchNorm2d", "torch.nn.modules.activation.SiLU",
    "torch.nn.modules.upsampling.Upsample", "torch.nn.modules.pooling.MaxPool2d",
    "torch.nn.modules.container.Sequential", "torch.nn.modules.container.ModuleList",
)
_STUBS: dict[str, type[_ModuleStub]] = {
    name: type(name.rpartition(".")[2], (_ModuleStub,), {"qualname": name})
    for name in _MODULE_NAMES
}
_MODEL_CLASSES = ("models.yolo.DetectionModel", "models.yolo.Model")


class _StorageType:
    __slots__ = ("dtype",)

    def __init__(self, dtype: torch.dtype) -> None:
        self.dtype = dtype


_STORAGE_TYPES = {
    f"torch.{name}Storage": _StorageType(dtype) for name, dtype in (
        ("Double", torch.float64), ("Float", torch.float32), ("Half", torch.float16), ("BFloat16", torch.bfloat16),
        ("Long", torch.int64), ("Int", torch.int32), ("Short", torch.int16), ("Char", torch.int8),
        ("Byte", torch.uint8), ("Bool", torch.bool),
    )
}


class _Storage:
    __slots__ = ("data", "dtype", "numel")

    def __init__(self, data: bytes, dtype: torch.dtype, numel: int) -> None:
        self.data, self.dtype, self.numel = data, dtype, numel


class _TensorRef:
    """What torch._utils._rebuild_tensor_v2 was asked to build; made into a tensor only after unpickling."""

    __slots__ = ("storage", "offset", "size", "stride")

    def __init__(self, storage: Any, offset: Any, size: Any, stride: Any) -> None:
        self.storage, self.offset, self.size, self.stride = storage, offset, size, stride


class _Opaque:
    """A metadata value we never read (numpy scalars in best_fitness, paths in opt): its name, not the object."""

    __slots__ = ("name",)

    def __init__(self, name: str) -> None:
        self.name = name

    def __call__(self, *args: Any, **kwargs: Any) -> _Opaque:
        return _Opaque(self.name)

    def __setstate__(self, state: Any) -> None:
        pass


def _rebuild_tensor(storage: Any, offset: Any, size: Any, stride: Any, *_: Any) -> _TensorRef:
    return _TensorRef(storage, offset, size, stride)


def _rebuild_parameter(data: Any, *_: Any) -> Any:
    return data


def _latin1_bytes(text: Any, encoding: Any = "latin1") -> bytes:
    # Pickle protocol 2 (torch.save's) writes a bytes value, e.g. inside a numpy scalar, as
    # _codecs.encode(text, "latin1"); only that form is accepted.
    if not (isinstance(text, str) and encoding == "latin1"):
        raise TypeError("_codecs.encode other than of a str to latin1")
    return text.encode("latin1")


_CALLABLES: dict[str, Any] = {
    "torch._utils._rebuild_tensor_v2": _rebuild_tensor,
    "torch._utils._rebuild_parameter": _rebuild_parameter,
    "torch._utils._rebuild_parameter_with_state": _rebuild_parameter,
    "collections.OrderedDict": collections.OrderedDict,
    "builtins.set": set,
    "__builtin__.set": set,  # protocol 2 writes Python 2's module names (pickle's fix_imports)
    "_codecs.encode": _latin1_bytes,
}
_OPAQUE = (
    "numpy.core.multiarray._reconstruct", "numpy._core.multiarray._reconstruct", "numpy.ndarray", "numpy.dtype",
    "numpy.core.multiarray.scalar", "numpy._core.multiarray.scalar", "pathlib.PosixPath", "pathlib.WindowsPath",
    *(f"torch.{t}" for t in ("float16", "float32", "float64", "bfloat16", "int64", "int32", "uint8", "bool")),
)


class _Unpickler(pickle.Unpickler):
    def __init__(self, data: bytes, archive: zipfile.ZipFile, prefix: str, path: Path) -> None:
        super().__init__(io.BytesIO(data))
        self.archive, self.prefix, self.path = archive, prefix, path
        self.storages: dict[str, _Storage] = {}

    def find_class(self, module: str, name: str) -> Any:
        full = f"{module}.{name}"
        for table in (_STUBS, _CALLABLES, _STORAGE_TYPES):
            if full in table:
                return table[full]
        if full in _OPAQUE:
            return _Opaque(full)
        hint = (" (a yolov5 module this detector does not implement: it takes v6.0+ Conv/C3/SPPF/Detect models)"
                if module.startswith("models.") else "")
        raise CheckpointError(f"{self.path}: refused: the pickle asks for {full}, which a yolov5 detection "
                              f"checkpoint does not need{hint}; nothing in the file was run")

    def persistent_load(self, pid: Any) -> _Storage:
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage"
                and isinstance(pid[1], _StorageType) and isinstance(pid[2], str) and isinstance(pid[4], int)):
            raise CheckpointError(f"{self.path}: malformed storage reference {pid!r:.80}")
        _, stype, key, _location, numel = pid
        if key not in self.storages:
            try:
                data = self.archive.read(f"{self.prefix}data/{key}")
            except KeyError:
                raise CheckpointError(f"{self.path}: storage {key!r} missing from the archive") from None
            if len(data) < numel * stype.dtype.itemsize:
                raise CheckpointError(f"{self.path}: storage {key!r} is shorter than its {numel} elements")
            self.storages[key] = _Storage(data, stype.dtype, numel)
        return self.storages[key]


def _unpickle(path: Path) -> Any:
    try:
        archive = zipfile.ZipFile(path)
    except zipfile.BadZipFile:
        raise CheckpointError(f"{path}: not a torch zip checkpoint (torch ≥ 1.6 writes those; yolov5 v6.0+ "
                              "needs torch ≥ 1.7)") from None
    with archive:
        pickles = [n for n in archive.namelist() if n.endswith("/data.pkl") and n.count("/") == 1]
        if len(pickles) != 1:
            raise CheckpointError(f"{path}: no single data.pkl in the archive: not a torch checkpoint")
        prefix = pickles[0][: -len("data.pkl")]
        if f"{prefix}byteorder" in archive.namelist() and archive.read(f"{prefix}byteorder") != b"little":
            raise CheckpointError(f"{path}: big-endian checkpoint: not supported")
        try:
            return _Unpickler(archive.read(pickles[0]), archive, prefix, path).load()
        except CheckpointError:
            raise
        except Exception as e:  # any malformed pickle: the stand-ins refuse what they cannot hold
            raise CheckpointError(f"{path}: malformed checkpoint pickle ({type(e).__name__}: {e})") from None


def _tensor(ref: Any, what: str) -> torch.Tensor:
    if not (isinstance(ref, _TensorRef) and isinstance(ref.storage, _Storage)):
        raise CheckpointError(f"{what}: expected a tensor, got {type(ref).__name__}")
    st = ref.storage
    try:
        flat = (torch.frombuffer(bytearray(st.data), dtype=st.dtype, count=st.numel) if st.numel
                else torch.empty(0, dtype=st.dtype))
        t = flat.as_strided(tuple(ref.size), tuple(ref.stride), int(ref.offset)).clone()
    except (TypeError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"{what}: bad tensor ({e})") from None
    return t.float() if t.is_floating_point() else t


def _stub(obj: Any, what: str) -> _ModuleStub:
    if not isinstance(obj, _ModuleStub):
        raise CheckpointError(f"{what}: expected a module, got {type(obj).__name__}")
    return obj


def _state_dict(stub: _ModuleStub, prefix: str = "") -> dict[str, torch.Tensor]:
    """nn.Module.state_dict() of the pickled module tree: parameters and persistent buffers under their paths."""
    st = stub.state
    skip = st.get("_non_persistent_buffers_set") or set()
    out = {}
    for table in ("_parameters", "_buffers"):
        for name, ref in (st.get(table) or {}).items():
            if ref is not None and name not in skip:
                out[prefix + name] = _tensor(ref, prefix + name)
    for name, child in (st.get("_modules") or {}).items():
        if child is not None:
            out.update(_state_dict(_stub(child, prefix + name), f"{prefix}{name}."))
    return out


def _modules(stub: _ModuleStub) -> list[_ModuleStub]:
    children = [_stub(c, stub.qualname) for c in (stub.state.get("_modules") or {}).values() if c is not None]
    return [stub, *(m for c in children for m in _modules(c))]


def _names(raw: Any, nc: int) -> list[str]:
    if isinstance(raw, dict):  # yolov5 ≥ v7 keeps {index: name}
        raw = [raw[k] for k in sorted(raw)]
    if raw is None:
        raw = [f"class{i}" for i in range(nc)]
    if not isinstance(raw, list) or len(raw) != nc:
        raise CheckpointError(f"class names {raw!r:.80} do not match nc = {nc}")
    return [str(n) for n in raw]


def _config(yaml: Any) -> dict[str, Any]:
    """The keys of a yolov5 model yaml our builder reads, checked to be plain data."""
    keys = ("nc", "depth_multiple", "width_multiple", "anchors", "backbone", "head")
    if not isinstance(yaml, dict) or any(k not in yaml for k in keys):
        raise CheckpointError(f"the model's yaml lacks some of {keys}")

    def plain(v: Any) -> bool:
        return v is None or isinstance(v, (bool, int, float, str)) or (
            isinstance(v, list) and all(plain(x) for x in v))

    cfg = {k: yaml[k] for k in keys}
    if "activation" in yaml:
        cfg["activation"] = yaml["activation"]  # parse_model refuses it with the reason
    if not all(plain(v) for v in cfg.values()):
        raise CheckpointError("the model's yaml holds values other than numbers, strings and lists")
    return cfg


def _imgsz(opt: Any) -> int | None:
    """The square side yolov5's train.py trained at (opt.imgsz; img_size before v5), where the checkpoint says."""
    if not isinstance(opt, dict):
        return None
    v = opt.get("imgsz", opt.get("img_size"))
    if isinstance(v, list) and v:
        v = v[0]
    return v if isinstance(v, int) and not isinstance(v, bool) and 32 <= v <= 4096 else None


def import_checkpoint(path: str | Path, expect: list[str] | None = CLASS_NAMES) -> tuple[DetectionModel, list[str],
                                                                                        int | None]:
    """Our model (eval, fp32, CPU), its class names and the image size it was trained at (None where the
    checkpoint does not say) from a yolov5 train.py checkpoint; CheckpointError if refused, also where its class
    names are not `expect` in that order (the cell takes class 0 for the petiole).

    Like yolov5's attempt_load, the EMA weights are taken when the checkpoint has them, else 'model'.
    """
    path = Path(path)
    ckpt = _unpickle(path)
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"{path}: not a yolov5 checkpoint (the pickle holds a {type(ckpt).__name__})")
    src = ckpt.get("ema") if isinstance(ckpt.get("ema"), _ModuleStub) else ckpt.get("model")
    if not (isinstance(src, _ModuleStub) and src.qualname in _MODEL_CLASSES):
        raise CheckpointError(f"{path}: no yolov5 detection model under 'ema' or 'model'")
    try:
        for m in _modules(src):
            eps = m.state.get("eps")
            if m.qualname.endswith(".BatchNorm2d") and eps != 1e-3:
                raise CheckpointError(f"BatchNorm2d eps = {eps!r}, where yolov5 and this detector use 0.001")
        state = _state_dict(src)
        cfg = _config(src.state.get("yaml"))
        layers = _stub(src.state.get("_modules", {}).get("model"), "model.model")
        detect = list((layers.state.get("_modules") or {}).values())[-1]
        if not (isinstance(detect, _ModuleStub) and detect.qualname == "models.yolo.Detect"):
            raise CheckpointError("the last layer is not models.yolo.Detect")
        cfg["nc"] = detect.state.get("nc")
        model = DetectionModel(cfg)
        model.load_state_dict(state, strict=True)
        names = _names(src.state.get("names"), model.nc)
    except CheckpointError as e:
        raise CheckpointError(f"{path}: {e}") from None
    except (ValueError, RuntimeError, TypeError, KeyError, IndexError, AttributeError) as e:
        raise CheckpointError(f"{path}: does not fit a yolov5 v6.0+ model ({str(e).splitlines()[0]})") from None
    if expect is not None and names != list(expect):
        raise CheckpointError(f"{path}: classes {names}; the cell's detector takes {list(expect)} in that order (it "
                              "reads class 0 as the petiole): train with data.yaml names in that order")
    return model.eval(), names, _imgsz(ckpt.get("opt"))
