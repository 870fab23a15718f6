"""The detector network, its decode, pre/postprocessing, weights file, ONNX parity and the Detector."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from app.perception.detector import Detection, Detector
from models import processing, runtime, weights
from models.processing import Letterbox, fit_shape, letterbox, nms, postprocess, preprocess
from models.yolo import Detect, DetectionModel, count_params, gflops
from models.yolov5s import ANCHORS, CLASS_NAMES, yolov5s

SMALL_HW = (256, 320)  # where the size does not matter: keeps the tests quick


@pytest.fixture(scope="module")
def model() -> DetectionModel:
    torch.manual_seed(0)
    m = DetectionModel(yolov5s(2)).eval()
    # A random network passes no box: make the P5 level confident so detections exist to compare.
    with torch.no_grad():
        m.model[-1].m[2].bias.view(3, -1)[:, 4] = 4.0
    return m


@pytest.fixture(scope="module")
def meta(model: DetectionModel) -> weights.ModelMeta:
    return weights.meta_of(model, CLASS_NAMES, SMALL_HW, "test")


@pytest.fixture(scope="module")
def onnx_path(model, meta, tmp_path_factory) -> str:
    path = tmp_path_factory.mktemp("onnx") / "detector.onnx"
    runtime.export_onnx(model, meta, path)
    return str(path)


def test_yolov5s_80_classes_parameters_and_gflops():
    m = DetectionModel(yolov5s(80))
    assert count_params(m) == 7_235_389
    assert gflops(m) == pytest.approx(16.5, rel=0.01)


def test_state_dict_has_yolov5_names_and_anchors_in_stride_units(model):
    sd = model.state_dict()
    for key in ("model.0.conv.weight", "model.0.bn.running_var", "model.2.m.0.cv1.conv.weight",
                "model.9.cv2.conv.weight", "model.24.anchors", "model.24.m.0.weight", "model.24.m.2.bias"):
        assert key in sd
    assert "model.24.stride" not in sd  # yolov5 checkpoints have none: strides follow from the config
    assert model.model[0].conv.kernel_size == (6, 6)
    assert model.stride.tolist() == [8.0, 16.0, 32.0]
    expected = torch.tensor(ANCHORS, dtype=torch.float32).view(3, 3, 2) / torch.tensor([8.0, 16.0, 32.0]).view(3, 1, 1)
    assert torch.equal(sd["model.24.anchors"], expected)
    assert sd["model.24.m.0.weight"].shape == (3 * 7, 128, 1, 1)


def _sigmoid(v: float) -> float:
    return 1 / (1 + math.exp(-v))


def test_detect_decode_matches_hand_computation():
    det = Detect(nc=2, anchors=[[10, 13, 16, 30, 33, 23], [30, 61, 62, 45, 59, 119]], ch=[4, 4]).eval()
    with torch.no_grad():
        det.stride.copy_(torch.tensor([8.0, 16.0]))
        det.anchors /= det.stride.view(-1, 1, 1)
        for conv in det.m:
            conv.weight.zero_()
            conv.bias.zero_()
        # Level 1, anchor 2 (59×119 px): the conv's output channels are anchor-major, 7 fields per anchor.
        det.m[1].bias[2 * 7: 3 * 7] = torch.tensor([0.3, -0.7, 0.2, -1.1, 2.0, 0.5, -0.5])
    xs = [torch.zeros(1, 4, 4, 6), torch.zeros(1, 4, 2, 3)]  # levels of ny × nx = 4×6 and 2×3 cells
    out = det(xs)
    assert out.shape == (1, 3 * (24 + 6), 7)
    # Row of level 1, anchor 2, cell (x=2, y=1): after level 0's rows, anchor-major, then y, then x.
    row = out[0, 3 * 24 + 2 * 6 + 1 * 3 + 2].tolist()
    stride = 16
    assert row[0] == pytest.approx((2 * _sigmoid(0.3) - 0.5 + 2) * stride, abs=1e-4)
    assert row[1] == pytest.approx((2 * _sigmoid(-0.7) - 0.5 + 1) * stride, abs=1e-4)
    assert row[2] == pytest.approx((2 * _sigmoid(0.2)) ** 2 * 59, abs=1e-4)
    assert row[3] == pytest.approx((2 * _sigmoid(-1.1)) ** 2 * 119, abs=1e-4)
    assert row[4:] == pytest.approx([_sigmoid(2.0), _sigmoid(0.5), _sigmoid(-0.5)], abs=1e-6)
    # A zero logit anywhere else: σ = 0.5, so the centre is the cell's centre and wh the anchor.
    row0 = out[0, 1 * 24 + 3 * 6 + 5].tolist()  # level 0, anchor 1 (16×30), cell (5, 3)
    assert row0[:4] == pytest.approx([(5 + 0.5) * 8, (3 + 0.5) * 8, 16, 30], abs=1e-4)


def test_training_mode_returns_raw_maps(model):
    model.train()
    try:
        raw = model(torch.zeros(1, 3, 64, 96))
    finally:
        model.eval()
    assert [tuple(r.shape) for r in raw] == [(1, 3, 8, 12, 7), (1, 3, 4, 6, 7), (1, 3, 2, 3, 7)]


def _pred(rows: list[list[float]]) -> np.ndarray:
    """Decoded rows cx cy w h obj p0 p1."""
    return np.array(rows, dtype=np.float32)


def test_nms_suppresses_overlap_of_one_class_only():
    # Boxes 0 and 1: IoU = 90·100 / (2·100·100 − 90·100) = 0.82; box 2 sits on 0 but is class 1.
    pred = _pred([[50, 50, 100, 100, 0.9, 0.9, 0.1], [60, 50, 100, 100, 0.8, 0.9, 0.1],
                  [50, 50, 100, 100, 0.7, 0.1, 0.9]])
    out = postprocess(pred, 0.25, 0.45)
    assert out[:, 5].tolist() == [0, 1]
    assert out[0, :5].tolist() == pytest.approx([0, 0, 100, 100, 0.81])
    assert out[1, 4] == pytest.approx(0.63)


def test_nms_iou_threshold_is_strict_and_greedy():
    # IoU(a, b) = IoU(b, c) = 20/40 = 0.5, IoU(a, c) = 10/50 = 0.2. Best a: b goes, c stays as b is gone.
    boxes = np.array([[0, 0, 30, 10], [10, 0, 40, 10], [20, 0, 50, 10]], dtype=np.float32)
    assert nms(boxes, np.array([0.9, 0.8, 0.7]), 0.45).tolist() == [0, 2]
    assert nms(boxes, np.array([0.9, 0.8, 0.7]), 0.5).tolist() == [0, 1, 2]  # IoU equal to the threshold stays
    assert nms(boxes, np.array([0.7, 0.9, 0.8]), 0.45).tolist() == [1]  # best b takes both


def test_postprocess_confidence_is_objectness_times_class():
    # obj 0.6 passes the cheap cut, but 0.6 × 0.3 = 0.18 < 0.25.
    pred = _pred([[50, 50, 10, 10, 0.6, 0.3, 0.2], [150, 50, 10, 10, 0.2, 1.0, 0.0]])
    assert postprocess(pred, 0.25, 0.45).shape == (0, 6)
    assert postprocess(np.zeros((0, 7), np.float32)).shape == (0, 6)


def test_postprocess_caps_detections_best_first():
    rng = np.random.default_rng(1)
    n = 50
    conf = rng.uniform(0.3, 1.0, n)
    pred = np.zeros((n, 7), np.float32)
    pred[:, 0] = np.arange(n) * 20 + 10  # disjoint boxes
    pred[:, 1] = 10
    pred[:, 2:4] = 8
    pred[:, 4] = conf
    pred[:, 5] = 1.0
    out = postprocess(pred, 0.25, 0.45, max_det=7)
    assert len(out) == 7
    assert out[:, 4].tolist() == pytest.approx(np.sort(conf)[::-1][:7].tolist())


def test_default_input_shape_fits_the_camera():
    assert fit_shape((1280, 1024)) == (512, 640) == processing.DEFAULT_INPUT_HW
    assert fit_shape((1920, 1080)) == (384, 640)


@pytest.mark.parametrize("frame_wh", [(1280, 1024), (640, 480), (1000, 300), (300, 1000), (333, 777)])
def test_letterbox_round_trip(frame_wh):
    w, h = frame_wh
    frame = np.random.default_rng(0).integers(0, 255, (h, w, 3), dtype=np.uint8)
    image, lb = letterbox(frame, (512, 640))
    assert image.shape == (512, 640, 3)
    pts = np.array([[0, 0], [w, h], [w / 3, h / 7], [w - 0.5, 0.25]])
    back = lb.to_frame(lb.to_input(pts))
    np.testing.assert_allclose(back, pts, atol=1e-9)
    # The frame's corners land on the resized region, the rest is yolov5's grey.
    (x0, y0), (x1, y1) = lb.to_input(np.array([[0, 0], [w, h]]))
    assert 0 <= x0 and x1 <= 640 and 0 <= y0 and y1 <= 512
    assert min(x0, y0) == 0 or (x1, y1) == (640, 512)
    if x0 >= 1:
        assert (image[:, : int(x0)] == processing.PAD_VALUE).all()
    if y0 >= 1:
        assert (image[: int(y0)] == processing.PAD_VALUE).all()


def test_letterbox_of_the_camera_frame_is_a_plain_halving():
    frame = np.random.default_rng(0).integers(0, 255, (1024, 1280, 3), dtype=np.uint8)
    x, lb = preprocess(frame)
    assert lb == Letterbox((1280, 1024), (512, 640), (0.5, 0.5), (0, 0))
    assert x.shape == (1, 3, 512, 640) and x.dtype == np.float32 and x.flags.c_contiguous
    # INTER_AREA halving = the mean of each 2×2 block; channel 0 stays R.
    block = frame[:2, :2, 0].astype(np.float64).mean()
    assert x[0, 0, 0, 0] * 255 == pytest.approx(block, abs=0.51)


def test_boxes_go_back_to_frame_pixels_clipped():
    lb = Letterbox.fit((640, 480), (512, 640))  # 640×480 in 640×512: 16 px bands above and below
    boxes = np.array([[100, 16, 200, 116], [-5, 0, 700, 600]], dtype=np.float32)
    np.testing.assert_allclose(lb.boxes_to_frame(boxes), [[100, 0, 200, 100], [0, 0, 640, 480]])


def test_weights_file_round_trip(model, meta, tmp_path):
    path = tmp_path / "w.pt"
    weights.save(path, model, meta)
    # Our file must load through torch's safe unpickler alone.
    assert set(torch.load(path, weights_only=True)) == {"format", "meta", "state_dict"}
    loaded, meta2 = weights.load(path)
    assert meta2 == meta
    x = torch.rand(1, 3, *SMALL_HW)
    with torch.no_grad():
        assert torch.equal(loaded(x), model(x))


def test_the_height_a_detectors_petioles_look_at_travels_with_its_weights(model, meta, tmp_path):
    # Measured once for a network, it reaches the localiser whichever backend runs the network; a file written
    # before it was measured reads as 0, and a height no petiole has is refused.
    seen = dataclasses.replace(meta, petiole_sight=0.0013)
    path = tmp_path / "w.pt"
    weights.save(path, model, seen)
    assert Detector(runtime.open_backend(path), warmup=0).petiole_sight == 0.0013
    runtime.export_onnx(model, seen, tmp_path / "w.onnx")
    onnx = runtime.OnnxBackend(tmp_path / "w.onnx", ["CPUExecutionProvider"])
    assert Detector(onnx, warmup=0).petiole_sight == 0.0013
    old = json.loads(seen.to_json())
    del old["petiole_sight"]
    assert weights.ModelMeta.from_json(json.dumps(old)).petiole_sight == 0.0
    blob = torch.load(path, weights_only=True)
    blob["meta"] = json.dumps({**old, "petiole_sight": 0.5})
    torch.save(blob, tmp_path / "far.pt")
    with pytest.raises(weights.WeightsError, match="petiole_sight"):
        weights.load(tmp_path / "far.pt")


def test_weights_load_refuses_a_pickled_module(tmp_path):
    path = tmp_path / "module.pt"
    torch.save({"model": torch.nn.Conv2d(1, 1, 1)}, path)
    with pytest.raises(weights.WeightsError, match="not a weights file of ours"):
        weights.load(path)


def test_onnx_matches_torch(model, meta, onnx_path):
    torch_be = runtime.TorchBackend(model, meta)
    onnx_be = runtime.OnnxBackend(onnx_path, ["CPUExecutionProvider"])
    assert onnx_be.input_hw == SMALL_HW and onnx_be.names == CLASS_NAMES
    frame = np.random.default_rng(3).integers(0, 255, (600, 700, 3), dtype=np.uint8)
    x, _ = preprocess(frame, SMALL_HW)
    a, b = torch_be(x), onnx_be(x)
    assert a.shape == b.shape == (1, 3 * (32 * 40 + 16 * 20 + 8 * 10), 7)
    assert np.abs(a - b).max() <= 1e-4


def test_detector_gives_the_same_boxes_on_both_backends(model, meta, onnx_path):
    frame = np.random.default_rng(4).integers(0, 255, (1024, 1280, 3), dtype=np.uint8)
    found = [Detector(be, warmup=1).detect(frame) for be in
             (runtime.TorchBackend(model, meta), runtime.OnnxBackend(onnx_path, ["CPUExecutionProvider"]))]
    assert found[0], "the fixture's model should find something"
    assert len(found[0]) == len(found[1])
    for d0, d1 in zip(*found, strict=True):
        assert (d0.cls, d0.name) == (d1.cls, d1.name)
        assert d0.conf == pytest.approx(d1.conf, abs=1e-5)
        assert d0.box == pytest.approx(d1.box, abs=1e-3)
        assert 0 <= d0.box[0] <= d0.box[2] <= 1280 and 0 <= d0.box[1] <= d0.box[3] <= 1024


class _FixedBackend:
    """A backend whose output is given: the Detector's own arithmetic against a hand computation."""

    name = "fixed"
    names = CLASS_NAMES
    input_hw = (512, 640)

    def __init__(self, pred: np.ndarray) -> None:
        self.pred, self.calls = pred, 0

    def __call__(self, x: np.ndarray) -> np.ndarray:
        assert x.shape == (1, 3, 512, 640) and x.dtype == np.float32
        self.calls += 1
        return self.pred[None]


def test_detector_returns_frame_pixels_and_grasp_at_box_centre():
    # cx cy w h in input pixels of a 640×480 frame letterboxed into 640×512 (16 px band on top).
    be = _FixedBackend(_pred([[320, 116, 40, 20, 0.9, 0.1, 0.95], [10, 10, 4, 4, 0.1, 1.0, 0.0]]))
    det = Detector(be, warmup=3)
    assert be.calls == 3
    found = det.detect(np.zeros((480, 640, 3), np.uint8))
    assert found == [Detection(cls=1, name="stem_end", conf=pytest.approx(0.855), box=(300.0, 90.0, 340.0, 110.0),
                               grasp=(320.0, 100.0))]


def test_detector_and_backend_refuse_bad_settings(model, meta):
    with pytest.raises(ValueError, match="fp16 needs a CUDA device"):
        runtime.TorchBackend(model, meta, "cpu", half=True)
    with pytest.raises(ValueError, match="thresholds"):
        Detector(_FixedBackend(np.zeros((0, 7), np.float32)), conf_thres=1.5)
    with pytest.raises(ValueError, match="expected an"):
        Detector(_FixedBackend(np.zeros((0, 7), np.float32))).detect(np.zeros((10, 10), np.uint8))
