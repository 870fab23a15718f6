"""Import of yolov5 train.py checkpoints (whole pickled modules) and refusal of anything else; the CLI."""

from __future__ import annotations

import copy
import os
import pickle
import sys
import types
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

import models.yolo
from models import __main__ as cli
from models import weights
from models.yolo import C3, SPPF, Bottleneck, Concat, Conv, DetectionModel
from models.yolov5_import import CheckpointError, import_checkpoint
from models.yolov5s import yolov5s

# Our modules under yolov5's names; the module `models.common` exists only while a test registers it, as
# yolov5's exists only inside its repository. DetectionModel and Detect already live at yolov5's models.yolo.
_FAKES = {cls: type(cls.__name__, (cls,), {"__module__": "models.common", "__qualname__": cls.__name__})
          for cls in (Conv, Bottleneck, C3, SPPF, Concat)}
_COMMON = types.ModuleType("models.common")
for _fake in _FAKES.values():
    setattr(_COMMON, _fake.__name__, _fake)


def _as_yolov5(model: DetectionModel, monkeypatch: pytest.MonkeyPatch, top: str = "DetectionModel") -> DetectionModel:
    """model re-classed in place so that it pickles under yolov5's names (models.common.C3, …)."""
    monkeypatch.setitem(sys.modules, "models.common", _COMMON)
    for m in model.modules():
        if type(m) in _FAKES:
            m.__class__ = _FAKES[type(m)]
    if top != "DetectionModel":
        fake_top = type(top, (DetectionModel,), {"__module__": "models.yolo", "__qualname__": top})
        monkeypatch.setattr(models.yolo, top, fake_top, raising=False)
        model.__class__ = fake_top
    # Attributes yolov5's train.py leaves on the model and its Detect; its yaml, read by yaml.safe_load, holds
    # the string 'None' where our config has None.
    model.yaml["head"][1][3] = model.yaml["head"][5][3] = ["None", 2, "nearest"]
    model.names = {0: "petiole", 1: "stem_end"}
    model.hyp = {"lr0": 0.01}
    model.model[-1].grid = [torch.zeros(1)] * 3
    return model


def _trained(seed: int) -> DetectionModel:
    """A model whose BN statistics and anchors are not the defaults, as after training and AutoAnchor."""
    torch.manual_seed(seed)
    m = DetectionModel(yolov5s(2))
    with torch.no_grad():
        for mod in m.modules():
            if isinstance(mod, torch.nn.BatchNorm2d):
                mod.running_mean.uniform_(-0.1, 0.1)
                mod.running_var.uniform_(0.5, 1.5)
                mod.weight.uniform_(0.8, 1.2)
        m.model[-1].anchors.mul_(1.1)
    return m.eval()


def _save_yolov5_ckpt(path: Path, model: DetectionModel, ema: DetectionModel | None = None, imgsz: int = 640) -> None:
    torch.save({"epoch": -1, "best_fitness": np.array([0.61]), "model": model.half(),
                "ema": ema.half() if ema is not None else None, "updates": None, "optimizer": None,
                "opt": {"imgsz": imgsz, "save_dir": Path("runs/train/exp")}, "git": {"tag": "v7.0"},
                "date": "2024-05-01T12:00:00"}, path)


def _outputs(model: DetectionModel) -> torch.Tensor:
    with torch.no_grad():
        return model.float().eval()(torch.rand(1, 3, 128, 160, generator=torch.Generator().manual_seed(5)))


@pytest.mark.parametrize("top", ["DetectionModel", "Model"])
def test_yolov5_checkpoint_imports_with_the_same_outputs(tmp_path, monkeypatch, top):
    src = _trained(1)
    path = tmp_path / "best.pt"
    with monkeypatch.context() as mp:
        _save_yolov5_ckpt(path, _as_yolov5(copy.deepcopy(src), mp, top))
    # The source as the checkpoint holds it: fp16 weights, compared in fp32.
    expected = _outputs(copy.deepcopy(src).half())
    imported, names, imgsz = import_checkpoint(path)
    assert names == ["petiole", "stem_end"] and imgsz == 640
    assert type(imported) is DetectionModel and not imported.training
    assert all(p.dtype == torch.float32 for p in imported.parameters())
    torch.testing.assert_close(_outputs(imported), expected, rtol=0, atol=1e-5)


def test_ema_weights_are_preferred(tmp_path, monkeypatch):
    path = tmp_path / "last.pt"
    with monkeypatch.context() as mp:
        _save_yolov5_ckpt(path, _as_yolov5(_trained(1), mp), ema=_as_yolov5(_trained(2), mp))
    imported, _, _ = import_checkpoint(path)
    torch.testing.assert_close(_outputs(imported), _outputs(_trained(2).half()), rtol=0, atol=1e-5)


class _Evil:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def test_a_pickle_asking_for_another_callable_is_refused_unrun(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pt"
    torch.save({"model": _Evil(marker)}, path)
    with pytest.raises(CheckpointError, match=r"refused: the pickle asks for (posix|nt)\.system"):
        import_checkpoint(path)
    assert not marker.exists()


def test_builtins_eval_is_refused_too(tmp_path):
    path = tmp_path / "eval.pt"
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("archive/data.pkl", b"cbuiltins\neval\n(S'1+1'\ntR.")
    with pytest.raises(CheckpointError, match="builtins.eval"):
        import_checkpoint(path)


def test_a_yolov5_module_we_lack_is_refused_with_a_hint(tmp_path, monkeypatch):
    Focus = type("Focus", (torch.nn.Module,), {"__module__": "models.common"})  # yolov5 < v6.0's stem
    monkeypatch.setitem(sys.modules, "models.common", types.SimpleNamespace(Focus=Focus))
    path = tmp_path / "old.pt"
    torch.save({"model": Focus()}, path)
    with pytest.raises(CheckpointError, match=r"models\.common\.Focus.*v6\.0\+"):
        import_checkpoint(path)


def test_files_that_are_no_checkpoint_are_refused(tmp_path):
    legacy = tmp_path / "legacy.pt"
    legacy.write_bytes(pickle.dumps({"model": None}))
    with pytest.raises(CheckpointError, match="not a torch zip checkpoint"):
        import_checkpoint(legacy)
    state = tmp_path / "state.pt"
    torch.save({"model": DetectionModel(yolov5s(2)).state_dict()}, state)
    with pytest.raises(CheckpointError, match="no yolov5 detection model"):
        import_checkpoint(state)


def test_cli_import_then_export(tmp_path, monkeypatch, capsys):
    path = tmp_path / "best.pt"
    with monkeypatch.context() as mp:
        _save_yolov5_ckpt(path, _as_yolov5(_trained(1), mp))
    out = tmp_path / "detector.pt"
    assert cli.main(["import", str(path), str(out), "--input-shape", "256", "320"]) == 0
    model, meta = weights.load(out)
    assert meta.input_hw == (256, 320) and meta.names == ["petiole", "stem_end"]
    assert meta.cfg["anchors"][0][:2] == pytest.approx([11.0, 14.3], abs=0.01)  # AutoAnchor's, not the yaml's
    onnx_path = tmp_path / "detector.onnx"
    assert cli.main(["export", str(out), "--onnx", str(onnx_path)]) == 0
    assert onnx_path.stat().st_size > 1_000_000
    capsys.readouterr()


@pytest.mark.parametrize("names", [{0: "stem_end", 1: "petiole"}, {0: "petiole", 1: "stem_end", 2: "flower"}])
def test_a_checkpoint_whose_classes_are_not_the_detectors_is_refused(names, tmp_path, monkeypatch, capsys):
    path = tmp_path / "best.pt"
    with monkeypatch.context() as mp:
        model = _as_yolov5(DetectionModel(yolov5s(len(names))), mp)
        model.names = names
        _save_yolov5_ckpt(path, model)
    assert cli.main(["import", str(path), str(tmp_path / "detector.pt")]) == 2
    err = capsys.readouterr().err
    assert str(list(names.values())) in err and "in that order" in err and err.count("\n") == 1
    assert not (tmp_path / "detector.pt").exists()


def test_the_checkpoints_training_size_is_the_default_input_shape(tmp_path, monkeypatch, capsys):
    path = tmp_path / "best.pt"
    with monkeypatch.context() as mp:
        _save_yolov5_ckpt(path, _as_yolov5(_trained(1), mp), imgsz=320)
    out = tmp_path / "detector.pt"
    assert cli.main(["import", str(path), str(out)]) == 0
    assert weights.load(out)[1].input_hw == (256, 320)  # the 1280×1024 frame fitted to 320
    err = capsys.readouterr().err
    assert "warning" in err and "320×256" in err and "640×512" in err
    with monkeypatch.context() as mp:
        _save_yolov5_ckpt(path, _as_yolov5(_trained(1), mp), imgsz=640)
    assert cli.main(["import", str(path), str(out)]) == 0
    assert weights.load(out)[1].input_hw == (512, 640) and "warning" not in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["import", "missing.pt", "x.pt"], "missing.pt"),
    (["export", "missing.pt", "--onnx", "x.onnx"], "missing.pt"),
    (["export", "w.pt"], "--onnx"),
    (["frobnicate"], "invalid choice"),
])
def test_cli_bad_input_is_one_line_and_exit_2(argv, message, capsys):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and "Traceback" not in err
