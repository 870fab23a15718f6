"""YOLOv5 (v6.0+ layout) in plain torch: yolov5's modules under yolov5's names, built from a config dict.

The module tree and attribute names are those of ultralytics/yolov5 (models/common.py, models/yolo.py), so
the state dict has the names of a yolov5 checkpoint (`model.0.conv.weight`, `model.2.m.0.cv1.conv.weight`,
`model.24.anchors`, `model.24.m.0.weight`, …) and a checkpoint's tensors load as they are. Config dicts are
yolov5's yaml as Python (see models/yolov5s.py); nothing in them is evaluated.

In eval mode the network returns the decoded predictions, (batch, N, 5 + nc) in input pixels: box centre x, y,
width, height, objectness, class probabilities; the decode is part of the graph so that ONNX and TensorRT run
it too. In training mode it returns the raw per-level maps (batch, na, ny, nx, 5 + nc) the loss wants.
"""

from __future__ import annotations

import copy
import math
from typing import Any

import torch
from torch import nn


class Conv(nn.Module):
    """Conv2d without bias → BatchNorm2d → SiLU; 'same' padding for odd kernels unless p is given."""

    def __init__(self, c1: int, c2: int, k: int = 1, s: int = 1, p: int | None = None, g: int = 1) -> None:
        super().__init__()
        self.conv = nn.Conv2d(c1, c2, k, s, k // 2 if p is None else p, groups=g, bias=False)
        # yolov5's initialize_weights sets these on every BatchNorm2d; its checkpoints were trained with them.
        self.bn = nn.BatchNorm2d(c2, eps=1e-3, momentum=0.03)
        self.act = nn.SiLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.bn(self.conv(x)))


class Bottleneck(nn.Module):
    """1×1 then 3×3 Conv, with a residual add when shapes allow and shortcut is asked for."""

    def __init__(self, c1: int, c2: int, shortcut: bool = True, g: int = 1, e: float = 0.5) -> None:
        super().__init__()
        c_ = int(c2 * e)
        self.cv1 = Conv(c1, c_, 1, 1)
        self.cv2 = Conv(c_, c2, 3, 1, g=g)
        self.add = shortcut and c1 == c2

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.cv2(self.cv1(x))
        return x + y if self.add else y


class C3(nn.Module):
    """CSP block with three convolutions: n Bottlenecks on one half, a 1×1 bypass on the other, fused by cv3."""

    def __init__(self, c1: int, c2: int, n: int = 1, shortcut: bool = True, g: int = 1, e: float = 0.5) -> None:
        super().__init__()
        c_ = int(c2 * e)
        self.cv1 = Conv(c1, c_, 1, 1)
        self.cv2 = Conv(c1, c_, 1, 1)
        self.cv3 = Conv(2 * c_, c2, 1)
        self.m = nn.Sequential(*(Bottleneck(c_, c_, shortcut, g, e=1.0) for _ in range(n)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.cv3(torch.cat((self.m(self.cv1(x)), self.cv2(x)), 1))


class SPPF(nn.Module):
    """Spatial pyramid pooling, fast: three chained k×k max pools equal SPP's parallel 5/9/13 pools."""

    def __init__(self, c1: int, c2: int, k: int = 5) -> None:
        super().__init__()
        c_ = c1 // 2
        self.cv1 = Conv(c1, c_, 1, 1)
        self.cv2 = Conv(c_ * 4, c2, 1, 1)
        self.m = nn.MaxPool2d(kernel_size=k, stride=1, padding=k // 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.cv1(x)
        y1 = self.m(x)
        y2 = self.m(y1)
        return self.cv2(torch.cat((x, y1, y2, self.m(y2)), 1))


class Concat(nn.Module):
    def __init__(self, dimension: int = 1) -> None:
        super().__init__()
        self.d = dimension

    def forward(self, xs: list[torch.Tensor]) -> torch.Tensor:
        return torch.cat(xs, self.d)


class Detect(nn.Module):
    """One 1×1 conv per level to na·(5 + nc) maps, and yolov5's decode of them.

    `anchors` (nl, na, 2) is in stride units, as yolov5 stores it; `stride` (nl,) in input pixels is a
    non-persistent buffer, so it follows .to()/.half() but is not in the state dict (yolov5's is not either).
    """

    def __init__(self, nc: int, anchors: list[list[float]], ch: list[int]) -> None:
        super().__init__()
        self.nc = nc
        self.no = nc + 5
        self.nl = len(anchors)
        self.na = len(anchors[0]) // 2
        # In pixels until DetectionModel knows the strides and divides.
        self.register_buffer("anchors", torch.tensor(anchors, dtype=torch.float32).view(self.nl, -1, 2))
        self.register_buffer("stride", torch.ones(self.nl), persistent=False)
        self.m = nn.ModuleList(nn.Conv2d(c, self.no * self.na, 1) for c in ch)

    def forward(self, xs: list[torch.Tensor]) -> torch.Tensor | list[torch.Tensor]:
        raw = []
        for conv, x in zip(self.m, xs, strict=True):
            x = conv(x)
            bs, _, ny, nx = x.shape
            raw.append(x.view(bs, self.na, self.no, ny, nx).permute(0, 1, 3, 4, 2).contiguous())
        if self.training:
            return raw
        return torch.cat([self.decode(i, x) for i, x in enumerate(raw)], 1)

    def decode(self, i: int, x: torch.Tensor) -> torch.Tensor:
        """Level i's raw (bs, na, ny, nx, no) → (bs, na·ny·nx, no): xy = (2σ − 0.5 + cell)·stride, wh = (2σ)²·anchor."""
        bs, na, ny, nx, no = x.shape
        yv, xv = torch.meshgrid(torch.arange(ny, device=x.device, dtype=x.dtype),
                                torch.arange(nx, device=x.device, dtype=x.dtype), indexing="ij")
        grid = torch.stack((xv, yv), 2).view(1, 1, ny, nx, 2) - 0.5
        anchor = (self.anchors[i] * self.stride[i]).view(1, na, 1, 1, 2)
        xy, wh, conf = x.sigmoid().split((2, 2, self.nc + 1), 4)
        xy = (xy * 2 + grid) * self.stride[i]
        wh = (wh * 2) ** 2 * anchor
        return torch.cat((xy, wh, conf), 4).view(bs, -1, no)


MODULES: dict[str, type[nn.Module]] = {
    "Conv": Conv, "Bottleneck": Bottleneck, "C3": C3, "SPPF": SPPF, "Concat": Concat, "Detect": Detect,
    "nn.Upsample": nn.Upsample,
}


def _make_divisible(x: float, divisor: int = 8) -> int:
    return math.ceil(x / divisor) * divisor


def parse_model(cfg: dict[str, Any], ch_in: int = 3) -> tuple[nn.Sequential, list[int], list[int]]:
    """yolov5's parse_model without eval: (layers, indices whose outputs later layers read, Detect strides).

    Each layer gets .i (its index) and .f (where its input comes from), which forward() follows.
    """
    nc, gd, gw = cfg["nc"], cfg["depth_multiple"], cfg["width_multiple"]
    anchors = cfg["anchors"]
    if "activation" in cfg:
        raise ValueError(f"activation {cfg['activation']!r}: only yolov5's default SiLU is supported")
    rows = cfg["backbone"] + cfg["head"]
    detect_from = rows[-1][0]
    if isinstance(anchors, int):  # yolov5's "anchors: 3" = computed by AutoAnchor; the values come with the weights
        anchors = [[0.0] * (2 * anchors)] * len(detect_from)
    no = len(anchors[0]) // 2 * (nc + 5)
    names = {"nc": nc, "anchors": anchors, "None": None}  # the names yolov5 evaluates in a row's args
    layers: list[nn.Module] = []
    save: list[int] = []
    ch = [ch_in]
    down: list[int] = []  # each layer's output stride in input pixels
    strides: list[int] = []
    for i, (f, n, name, row_args) in enumerate(rows):
        if name not in MODULES:
            raise ValueError(f"layer {i}: module {name!r} is not one of {sorted(MODULES)}")
        m = MODULES[name]
        args = [names.get(a, a) if isinstance(a, str) else a for a in row_args]
        n = max(round(n * gd), 1) if n > 1 else n
        first = f if isinstance(f, int) else f[0]
        d_in = down[first] if down else 1
        d_out = d_in
        if m in (Conv, Bottleneck, C3, SPPF):
            c1, c2 = ch[f], args[0]
            if c2 != no:
                c2 = _make_divisible(c2 * gw, 8)
            args = [c1, c2, *args[1:]]
            if m is C3:
                args.insert(2, n)
                n = 1
            if m is Conv:
                d_out = d_in * (args[3] if len(args) > 3 else 1) ** n
        elif m is Concat:
            c2 = sum(ch[x] for x in f)
        elif m is Detect:
            args.append([ch[x] for x in f])
            strides = [down[x] for x in f]
            c2 = no
        else:  # nn.Upsample(size, scale_factor, mode)
            c2 = ch[f]
            d_out = int(d_in / args[1])
        module = nn.Sequential(*(m(*args) for _ in range(n))) if n > 1 else m(*args)
        module.i, module.f = i, f
        save.extend(x % i for x in ([f] if isinstance(f, int) else f) if x != -1)
        layers.append(module)
        if i == 0:
            ch = []
        ch.append(c2)
        down.append(d_out)
    if not isinstance(layers[-1], Detect):
        raise ValueError("the last layer must be Detect")
    return nn.Sequential(*layers), sorted(save), strides


class DetectionModel(nn.Module):
    """The detector network of a yolov5 config (models/yolov5s.py); `yaml` keeps the config, as in yolov5."""

    def __init__(self, cfg: dict[str, Any], ch: int = 3) -> None:
        super().__init__()
        self.yaml = copy.deepcopy(cfg)
        self.model, self.save, strides = parse_model(self.yaml, ch)
        detect = self.model[-1]
        with torch.no_grad():
            detect.stride.copy_(torch.tensor(strides, dtype=torch.float32))
            detect.anchors /= detect.stride.view(-1, 1, 1)
        self._initialize_biases()

    @property
    def stride(self) -> torch.Tensor:
        return self.model[-1].stride

    @property
    def nc(self) -> int:
        return self.model[-1].nc

    def forward(self, x: torch.Tensor) -> torch.Tensor | list[torch.Tensor]:
        y: list[torch.Tensor | None] = []
        for m in self.model:
            if m.f != -1:
                x = y[m.f] if isinstance(m.f, int) else [x if j == -1 else y[j] for j in m.f]
            x = m(x)
            y.append(x if m.i in self.save else None)
        return x

    def _initialize_biases(self) -> None:
        # yolov5's prior (arXiv:1708.02002 §3.3): about 8 objects per 640² image, class probability 0.6/nc, so
        # an untrained head starts near the data's rates instead of 0.5 everywhere.
        detect = self.model[-1]
        with torch.no_grad():
            for conv, s in zip(detect.m, detect.stride.tolist(), strict=True):
                b = conv.bias.view(detect.na, -1)
                b[:, 4] += math.log(8 / (640 / s) ** 2)
                b[:, 5:] += math.log(0.6 / (detect.nc - 0.99))


def count_params(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def gflops(model: DetectionModel, input_hw: tuple[int, int] = (640, 640)) -> float:
    """Conv FLOPs (2 × multiply-accumulates, bias not counted) of one image, in 1e9: yolov5's thop-based figure.

    The forward runs on a copy on torch's meta device, so it costs shapes only, no arithmetic.
    """
    macs = 0

    def count(m: nn.Conv2d, _inputs: Any, out: torch.Tensor) -> None:
        nonlocal macs
        macs += out.numel() * (m.in_channels // m.groups) * m.kernel_size[0] * m.kernel_size[1]

    probe = copy.deepcopy(model).to("meta").eval()
    for m in probe.modules():
        if isinstance(m, nn.Conv2d):
            m.register_forward_hook(count)
    with torch.no_grad():
        probe(torch.zeros(1, 3, *input_hw, device="meta"))
    return 2 * macs / 1e9
