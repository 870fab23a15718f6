"""YOLO-format data sets (labelImg's and yolov5's layout) for training and validation.

data.yaml names `path`, `train`, `val` (image folders, relative to path), `nc` and `names`; each image
`images/<split>/NAME.jpg` has `labels/<split>/NAME.txt` with lines "class cx cy w h" normalised to the image.
A missing or malformed label file, a class id out of range or an empty image folder is an error naming the
file (DatasetError): a grower's mislabelled photo should stop training at once, not poison it silently.

Training samples are crops at the network's own scale: every image is letterboxed to the inference input
shape exactly as the detector does (models.processing.letterbox), then cropped. The network is fully
convolutional, so a 320×320 crop teaches what the full 640×512 input would, for a third of the arithmetic.
Augmentation: mosaic of four crops, scale jitter, HSV, left-right and up-down flips (the camera looks
straight down: the belt has no up). Every sample is a function of (seed, epoch, index) only, so an
interrupted training resumes with the same data order and the same augmentations.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml

from app.errors import CellError
from models.processing import DEFAULT_INPUT_HW, letterbox

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")


class DatasetError(CellError, ValueError):
    """A data set that cannot be used; the message names the file."""


@dataclass(frozen=True)
class DataSpec:
    root: Path
    train: list[Path]
    val: list[Path]
    names: list[str]


@dataclass(frozen=True)
class Item:
    image: Path
    labels: np.ndarray  # (n, 5): class, cx, cy, w, h normalised


def read_spec(path: str | Path) -> DataSpec:
    p = Path(path)
    try:
        d = yaml.safe_load(p.read_text(encoding="utf-8"))
    except OSError as e:
        raise DatasetError(f"{p}: cannot read ({e.strerror})") from None
    except UnicodeDecodeError as e:
        raise DatasetError(f"{p}: not UTF-8 text (byte {e.start})") from None
    except RecursionError:
        raise DatasetError(f"{p}: nested too deep for a data set description") from None
    except yaml.YAMLError as e:
        raise DatasetError(f"{p}: not valid YAML ({str(e).splitlines()[0]})") from None
    if not isinstance(d, dict):
        raise DatasetError(f"{p}: expected a mapping with path, train, val, nc, names")
    for key in ("train", "val", "names"):
        if key not in d:
            raise DatasetError(f"{p}: key '{key}' missing")
    names = d["names"]
    if isinstance(names, dict):
        names = [names[k] for k in sorted(names)]
    if not isinstance(names, list) or not names:
        raise DatasetError(f"{p}: 'names' must be a list of class names")
    if "nc" in d and d["nc"] != len(names):
        raise DatasetError(f"{p}: nc = {d['nc']} but {len(names)} names")
    root = Path(d.get("path") or p.parent)
    if not root.is_absolute():
        root = (p.parent / root).resolve()
    def folders(key: str) -> list[Path]:
        v = d[key]
        return [root / x for x in (v if isinstance(v, list) else [v])]

    return DataSpec(root, folders("train"), folders("val"), [str(n) for n in names])


def _label_dir(images: Path) -> Path:
    # yolov5's rule: the last 'images' folder in the path becomes 'labels'.
    parts = list(images.parts)
    for i in range(len(parts) - 1, -1, -1):
        if parts[i] == "images":
            parts[i] = "labels"
            return Path(*parts)
    raise DatasetError(f"{images}: image folder must lie under an 'images' folder (labels go under 'labels')")


def read_labels(path: Path, nc: int) -> np.ndarray:
    if not path.is_file():
        raise DatasetError(f"{path}: label file missing (an image without objects needs an empty file)")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise DatasetError(f"{path}: not UTF-8 text (byte {e.start}); a label file is lines 'class cx cy w h'") \
            from None
    except OSError as e:
        raise DatasetError(f"{path}: cannot read ({e.strerror})") from None
    return parse_labels(text, str(path), nc)


def parse_labels(text: str, where: str, nc: int) -> np.ndarray:
    """The (n, 5) rows of a label file's text; DatasetError naming `where` and the line otherwise."""
    rows = []
    for no, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        parts = line.split()
        if len(parts) != 5:
            raise DatasetError(f"{where}:{no}: expected 'class cx cy w h', got {line!r}")
        try:
            cls = int(parts[0])
            vals = [float(v) for v in parts[1:]]
        except ValueError:
            raise DatasetError(f"{where}:{no}: not numbers: {line!r}") from None
        if not 0 <= cls < nc:
            raise DatasetError(f"{where}:{no}: class id {cls} out of range 0..{nc - 1}")
        if not all(math.isfinite(v) and 0.0 <= v <= 1.0 for v in vals) or vals[2] <= 0 or vals[3] <= 0:
            raise DatasetError(f"{where}:{no}: box values must be normalised to (0, 1]: {line!r}")
        rows.append([cls, *vals])
    return np.array(rows, dtype=np.float32).reshape(-1, 5)


def scan(folders: Path | list[Path], nc: int) -> list[Item]:
    """Every image of a split (one folder or several) with its labels, validated."""
    if isinstance(folders, list):
        return [it for f in folders for it in scan(f, nc)]
    images = folders
    if not images.is_dir():
        raise DatasetError(f"{images}: image folder missing")
    files = sorted(f for f in images.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise DatasetError(f"{images}: no images ({', '.join(IMAGE_SUFFIXES)})")
    labels = _label_dir(images)
    return [Item(f, read_labels(labels / f"{f.stem}.txt", nc)) for f in files]


def load_input(item: Item, input_hw: tuple[int, int] = DEFAULT_INPUT_HW) -> tuple[np.ndarray, np.ndarray]:
    """The letterboxed RGB input image and its boxes (n, 5: class, x1, y1, x2, y2) in input pixels."""
    bgr = cv2.imread(str(item.image), cv2.IMREAD_COLOR)
    if bgr is None:
        raise DatasetError(f"{item.image}: cannot decode the image")
    h, w = bgr.shape[:2]
    img, lb = letterbox(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), input_hw)
    lab = item.labels
    xy = np.stack([(lab[:, 1] - lab[:, 3] / 2) * w, (lab[:, 2] - lab[:, 4] / 2) * h,
                   (lab[:, 1] + lab[:, 3] / 2) * w, (lab[:, 2] + lab[:, 4] / 2) * h], 1)
    boxes = lb.to_input(xy.reshape(-1, 2, 2)).reshape(-1, 4)
    return img, np.concatenate([lab[:, :1], boxes], 1).astype(np.float32)


@dataclass(frozen=True)
class Augment:
    """yolov5's hyp.scratch-low values where they apply."""

    mosaic: float = 0.5
    scale: float = 0.25
    hsv_h: float = 0.015
    hsv_s: float = 0.7
    hsv_v: float = 0.4
    flip_lr: float = 0.5
    flip_ud: float = 0.5


class TrainSet:
    """Crops of letterboxed training images, cached in memory (a few hundred MB for a thousand frames)."""

    def __init__(self, items: list[Item], input_hw: tuple[int, int] = DEFAULT_INPUT_HW, crop: int = 320,
                 seed: int = 0, aug: Augment | None = None) -> None:
        self.items, self.crop, self.seed, self.aug = items, crop, seed, aug or Augment()
        self._cache = [load_input(it, input_hw) for it in items]

    def __len__(self) -> int:
        return len(self.items)

    def order(self, epoch: int) -> np.ndarray:
        return np.random.default_rng((self.seed, epoch, 1)).permutation(len(self.items))

    def _crop(self, idx: int, size: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        img, boxes = self._cache[idx]
        s = math.exp(rng.uniform(-self.aug.scale, self.aug.scale))
        src = int(round(size / s))
        h, w = img.shape[:2]
        if len(boxes) and rng.random() < 0.8:  # centred near an object most of the time
            b = boxes[rng.integers(len(boxes))]
            cx, cy = (b[1] + b[3]) / 2 + rng.uniform(-0.4, 0.4) * src, (b[2] + b[4]) / 2 + rng.uniform(-0.4, 0.4) * src
        else:
            cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        x0 = int(np.clip(cx - src / 2, 0, max(w - src, 0)))
        y0 = int(np.clip(cy - src / 2, 0, max(h - src, 0)))
        patch = img[y0 : y0 + src, x0 : x0 + src]
        if patch.shape[0] != src or patch.shape[1] != src:
            patch = cv2.copyMakeBorder(patch, 0, src - patch.shape[0], 0, src - patch.shape[1],
                                       cv2.BORDER_CONSTANT, value=(114, 114, 114))
        patch = cv2.resize(patch, (size, size), interpolation=cv2.INTER_LINEAR)
        out = boxes.copy()
        out[:, [1, 3]] = (out[:, [1, 3]] - x0) * (size / src)
        out[:, [2, 4]] = (out[:, [2, 4]] - y0) * (size / src)
        return patch, _clip_boxes(out, size, size)

    def sample(self, epoch: int, index: int) -> tuple[np.ndarray, np.ndarray]:
        """(crop, crop) uint8 RGB and boxes (n, 5: class, x1, y1, x2, y2) for position `index` of `epoch`."""
        rng = np.random.default_rng((self.seed, epoch, index, 2))
        idx = int(self.order(epoch)[index])
        c = self.crop
        if rng.random() < self.aug.mosaic:
            half = c // 2
            tiles = [self._crop(idx if k == 0 else int(rng.integers(len(self))), half, rng) for k in range(4)]
            img = np.full((c, c, 3), 114, np.uint8)
            parts = []
            for k, (tile, b) in enumerate(tiles):
                ox, oy = (k % 2) * half, (k // 2) * half
                img[oy : oy + half, ox : ox + half] = tile
                b = b.copy()
                b[:, [1, 3]] += ox
                b[:, [2, 4]] += oy
                parts.append(b)
            boxes = np.concatenate(parts)
        else:
            img, boxes = self._crop(idx, c, rng)
        img = _hsv(img, rng, self.aug)
        if rng.random() < self.aug.flip_lr:
            img = img[:, ::-1]
            boxes[:, [1, 3]] = c - boxes[:, [3, 1]]
        if rng.random() < self.aug.flip_ud:
            img = img[::-1]
            boxes[:, [2, 4]] = c - boxes[:, [4, 2]]
        return np.ascontiguousarray(img), boxes


def _clip_boxes(b: np.ndarray, w: int, h: int, min_keep: float = 0.4) -> np.ndarray:
    """Clip boxes to the crop; drop those that kept less than min_keep of their area or are tiny."""
    if not len(b):
        return b
    area = (b[:, 3] - b[:, 1]) * (b[:, 4] - b[:, 2])
    c = b.copy()
    c[:, [1, 3]] = c[:, [1, 3]].clip(0, w)
    c[:, [2, 4]] = c[:, [2, 4]].clip(0, h)
    kept = (c[:, 3] - c[:, 1]) * (c[:, 4] - c[:, 2])
    ok = (kept > min_keep * np.maximum(area, 1e-9)) & (c[:, 3] - c[:, 1] > 2) & (c[:, 4] - c[:, 2] > 2)
    return c[ok]


def _hsv(img: np.ndarray, rng: np.random.Generator, aug: Augment) -> np.ndarray:
    r = rng.uniform(-1, 1, 3) * [aug.hsv_h, aug.hsv_s, aug.hsv_v] + 1
    hue, sat, val = cv2.split(cv2.cvtColor(img, cv2.COLOR_RGB2HSV))
    x = np.arange(256, dtype=np.float32)
    lut_h = ((x * r[0]) % 180).astype(np.uint8)
    lut_s = np.clip(x * r[1], 0, 255).astype(np.uint8)
    lut_v = np.clip(x * r[2], 0, 255).astype(np.uint8)
    hsv = cv2.merge((cv2.LUT(hue, lut_h), cv2.LUT(sat, lut_s), cv2.LUT(val, lut_v)))
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
