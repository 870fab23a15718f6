"""Training on a cell's own labelled images: bad data stops with the file named; an interrupted training
resumes exactly where it was."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from app import config
from app.sim import dataset
from models import data, train
from models.loss import YoloLoss
from models.yolo import DetectionModel
from models.yolov5s import yolov5s


@pytest.fixture(scope="module")
def tiny_set(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("set")
    dataset.write(out, 5, seed=3, cfg=config.load(), progress=False)
    return out


def copy_set(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    spec = (dst / "data.yaml").read_text().replace(str(src.resolve()), str(dst.resolve()))
    (dst / "data.yaml").write_text(spec)
    return dst


def test_synthetic_set_is_a_valid_yolo_set(tiny_set):
    spec = data.read_spec(tiny_set / "data.yaml")
    assert spec.names == ["petiole", "stem_end"]
    items = data.scan(spec.train, 2) + data.scan(spec.val, 2)
    assert len(items) == 5 and all(len(it.labels) for it in items)
    img, boxes = data.load_input(items[0])
    assert img.shape == (512, 640, 3) and np.all(boxes[:, 3] > boxes[:, 1])
    truth = json.loads((tiny_set / "truth.json").read_text())
    assert len(truth["images"]) == 5


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (lambda d: (d / "labels/train/000000.txt").unlink(), "label file missing"),
        (lambda d: (d / "labels/train/000000.txt").write_text("0 0.5 0.5 0.1\n"), ":1: expected"),
        (lambda d: (d / "labels/train/000001.txt").write_text("7 0.5 0.5 0.1 0.1\n"), "class id 7 out of range"),
        (lambda d: (d / "labels/train/000001.txt").write_text("0 1.5 0.5 0.1 0.1\n"), "normalised"),
        (lambda d: [p.unlink() for p in (d / "images/val").iterdir()], "no images"),
    ],
)
def test_bad_data_names_the_file(tiny_set, tmp_path, damage, message):
    d = copy_set(tiny_set, tmp_path / "d")
    damage(d)
    spec = data.read_spec(d / "data.yaml")
    with pytest.raises(data.DatasetError, match=message):
        data.scan(spec.train, 2)
        data.scan(spec.val, 2)


def test_samples_depend_only_on_seed_epoch_and_index(tiny_set):
    spec = data.read_spec(tiny_set / "data.yaml")
    a = data.TrainSet(data.scan(spec.train, 2), crop=128, seed=5)
    b = data.TrainSet(data.scan(spec.train, 2), crop=128, seed=5)
    for epoch, index in ((0, 1), (3, 2)):
        (ia, ba), (ib, bb) = a.sample(epoch, index), b.sample(epoch, index)
        assert np.array_equal(ia, ib) and np.array_equal(ba, bb)
    assert not np.array_equal(a.order(0), a.order(1)) or len(a) < 3


def test_each_target_is_matched_to_its_cell_and_two_neighbours():
    model = DetectionModel(yolov5s(nc=2)).train()
    loss = YoloLoss(model, image_size=256)
    preds = model(torch.zeros(1, 3, 256, 256))
    # One 20×25 px box at (100.3, 60.7): P3 anchors (10,13), (16,30), (33,23) all within the ratio 4.
    t = torch.tensor([[0, 1, 100.3 / 256, 60.7 / 256, 20 / 256, 25 / 256]])
    tcls, tbox, indices, _ = loss.build_targets(preds, t)
    b, a, gj, gi = indices[0]
    assert len(b) == 3 * 3  # 3 anchors × (own cell + 2 neighbours)
    assert set(zip(gi.tolist(), gj.tolist(), strict=True)) == {(12, 7), (13, 7), (12, 8)}
    total, parts = loss(preds, t)
    assert torch.isfinite(total) and parts.shape == (3,)


def test_interrupted_training_resumes_with_the_same_schedule_and_data(tiny_set, tmp_path):
    cfg = dict(data=str(tiny_set / "data.yaml"), epochs=2, batch=2, crop=64, val_max=1, optimizer="adamw",
               lr0=0.001, momentum=0.9, warmup_epochs=1.0)
    train.train(train.TrainConfig(out=str(tmp_path / "straight"), **cfg), log=open("/dev/null", "w"))
    train.train(train.TrainConfig(out=str(tmp_path / "cut"), **cfg), log=open("/dev/null", "w"), stop_after=1)
    assert torch.load(tmp_path / "cut" / "last.ckpt", weights_only=True)["epoch"] == 0
    train.train(train.TrainConfig(out=str(tmp_path / "cut"), **cfg), resume=True, log=open("/dev/null", "w"))
    a = torch.load(tmp_path / "straight" / "last.ckpt", weights_only=True)
    b = torch.load(tmp_path / "cut" / "last.ckpt", weights_only=True)
    assert a["epoch"] == b["epoch"] == 1
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    assert (tmp_path / "cut" / "best.pt").is_file()
