"""python -m models train: train the detector on a YOLO-format data set (ours or a grower's labelled photos).

yolov5's recipe where it applies: its loss, warm-up (bias LR from 0.1, momentum from 0.8) then a linear LR
decay to lrf·lr0, an EMA of the weights (decay 0.9999 ramped in over the first updates, as yolov5), SGD with
Nesterov momentum and weight decay on the conv weights only, or AdamW. A checkpoint after every epoch holds
the model, the EMA, the optimiser and the epoch; `--resume` continues from it with the same schedule and,
because every sample is a function of (seed, epoch, index), the same data order and augmentations.

CPU here, CUDA with AMP where present; several GPUs with `torchrun --nproc_per_node N -m models train …`
(DDP: each rank takes every N-th sample of the epoch's order; rank 0 writes).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Sequence
from copy import deepcopy
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
from torch import nn

from models import weights
from models.data import Augment, DatasetError, TrainSet, read_spec, scan
from models.loss import YoloLoss
from models.processing import DEFAULT_INPUT_HW
from models.yolo import DetectionModel
from models.yolov5s import CLASS_NAMES, yolov5s


@dataclass(frozen=True)
class TrainConfig:
    data: str
    out: str
    epochs: int = 30
    batch: int = 16
    crop: int = 320
    lr0: float = 0.01
    lrf: float = 0.01
    momentum: float = 0.937
    weight_decay: float = 5e-4
    warmup_epochs: float = 2.0
    optimizer: str = "sgd"
    seed: int = 0
    init: str | None = None
    val_every: int = 1
    val_max: int = 60


class ModelEMA:
    """yolov5's exponential moving average of the model's state, decay ramped in as 1 − exp(−updates/2000)."""

    def __init__(self, model: nn.Module, decay: float = 0.9999, tau: float = 2000.0, updates: int = 0) -> None:
        self.ema = deepcopy(model).eval()
        self.decay, self.tau, self.updates = decay, tau, updates
        for p in self.ema.parameters():
            p.requires_grad_(False)

    def update(self, model: nn.Module) -> None:
        self.updates += 1
        d = self.decay * (1 - math.exp(-self.updates / self.tau))
        with torch.no_grad():
            msd = model.state_dict()
            for k, v in self.ema.state_dict().items():
                if v.dtype.is_floating_point:
                    v.mul_(d).add_(msd[k].detach(), alpha=1 - d)


def _param_groups(model: nn.Module) -> tuple[list, list, list]:
    """(BN weights, conv weights, biases): only conv weights take weight decay, as in yolov5."""
    bn, decay, bias = [], [], []
    for m in model.modules():
        if hasattr(m, "bias") and isinstance(m.bias, nn.Parameter):
            bias.append(m.bias)
        if isinstance(m, nn.BatchNorm2d):
            bn.append(m.weight)
        elif hasattr(m, "weight") and isinstance(m.weight, nn.Parameter):
            decay.append(m.weight)
    return bn, decay, bias


def _optimizer(model: nn.Module, cfg: TrainConfig) -> torch.optim.Optimizer:
    bn, decay, bias = _param_groups(model)
    if cfg.optimizer == "sgd":
        opt: torch.optim.Optimizer = torch.optim.SGD(bn, lr=cfg.lr0, momentum=cfg.momentum, nesterov=True)
    elif cfg.optimizer == "adamw":
        opt = torch.optim.AdamW(bn, lr=cfg.lr0, betas=(cfg.momentum, 0.999), weight_decay=0.0)
    else:
        raise ValueError(f"optimizer must be sgd or adamw, got {cfg.optimizer!r}")
    opt.add_param_group({"params": decay, "weight_decay": cfg.weight_decay})
    opt.add_param_group({"params": bias, "weight_decay": 0.0})
    return opt


def _collate(samples: list[tuple[np.ndarray, np.ndarray]], size: int) -> tuple[torch.Tensor, torch.Tensor]:
    imgs = torch.from_numpy(np.stack([s[0] for s in samples])).permute(0, 3, 1, 2).float().div_(255.0)
    rows = []
    for i, (_, b) in enumerate(samples):
        if len(b):
            cxcy = (b[:, 1:3] + b[:, 3:5]) / 2 / size
            wh = (b[:, 3:5] - b[:, 1:3]) / size
            rows.append(np.concatenate([np.full((len(b), 1), i), b[:, :1], cxcy, wh], 1))
    t = torch.from_numpy(np.concatenate(rows).astype(np.float32)) if rows else torch.zeros((0, 6))
    return imgs, t


def _save_checkpoint(path: Path, model: nn.Module, ema: ModelEMA, opt: torch.optim.Optimizer, epoch: int,
                     cfg: TrainConfig, best: float, history: list) -> None:
    from app.files import save_atomic

    state = {"model": model.state_dict(), "ema": ema.ema.state_dict(), "ema_updates": ema.updates,
             "optimizer": opt.state_dict(), "epoch": epoch, "config": json.dumps(asdict(cfg)),
             "best": best, "history": json.dumps(history)}
    save_atomic(path, lambda tmp: torch.save(state, tmp))  # a kill or a full disk leaves the previous one whole


def _dist() -> tuple[int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not torch.distributed.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        torch.distributed.init_process_group(backend)
    return (torch.distributed.get_rank() if world > 1 else 0), world


def train(cfg: TrainConfig, resume: bool = False, log=sys.stderr, stop_after: int | None = None) -> dict:
    """Train; returns the last validation figures. Writes OUT/last.ckpt, OUT/last.pt and OUT/best.pt.

    stop_after: end after that many epochs (of the schedule's cfg.epochs), as an interrupt would; --resume
    continues. For time-boxed runs on a slow machine."""
    rank, world = _dist()
    out = Path(cfg.out)
    ckpt_path = out / "last.ckpt"
    if resume:
        if not ckpt_path.is_file():
            raise DatasetError(f"{ckpt_path}: no checkpoint to resume from")
        blob = torch.load(ckpt_path, map_location="cpu", weights_only=True)
        cfg = TrainConfig(**json.loads(blob["config"]))
    spec = read_spec(cfg.data)
    if spec.names != CLASS_NAMES:
        raise DatasetError(f"{cfg.data}: classes {spec.names}; the cell's detector takes {CLASS_NAMES} in that order "
                           "(it reads class 0 as the petiole): name them so in data.yaml, with the label ids to match")
    train_items = scan(spec.train, len(spec.names))
    val_items = scan(spec.val, len(spec.names))
    device = torch.device(f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}" if torch.cuda.is_available() else "cpu")
    torch.manual_seed(cfg.seed)
    if cfg.init:
        model, meta_init = weights.load(cfg.init)
        if meta_init.names != spec.names:
            raise ValueError(f"{cfg.init}: classes {meta_init.names}, the data set has {spec.names}")
    else:
        model = DetectionModel(yolov5s(nc=len(spec.names)))
    # A fine-tune centres its petiole boxes where the network it starts from did, until measured anew.
    sight = meta_init.petiole_sight if cfg.init else 0.0
    model.to(device).train()
    ema = ModelEMA(model)
    opt = _optimizer(model, cfg)
    start, best, history = 0, -1.0, []
    if resume:
        model.load_state_dict(blob["model"])
        ema.ema.load_state_dict(blob["ema"])
        ema.updates = int(blob["ema_updates"])
        opt.load_state_dict(blob["optimizer"])
        start, best, history = int(blob["epoch"]) + 1, float(blob["best"]), json.loads(blob["history"])
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    net = torch.nn.parallel.DistributedDataParallel(model) if world > 1 else model
    data = TrainSet(train_items, DEFAULT_INPUT_HW, cfg.crop, cfg.seed, Augment())
    loss_fn = YoloLoss(model, image_size=cfg.crop)
    amp = device.type == "cuda"
    scaler = torch.amp.GradScaler("cuda", enabled=amp)
    per_rank = max(cfg.batch // world, 1)
    nb = max(len(data) // (per_rank * world), 1)
    warm_iters = max(round(cfg.warmup_epochs * nb), 100 if len(data) > 1000 else 10)
    names = spec.names
    results: dict = {}
    for epoch in range(start, cfg.epochs):
        order = np.arange(len(data))[rank::world]
        t0 = time.time()
        mloss = torch.zeros(3)
        for i in range(nb):
            it = i + nb * epoch
            frac = 1 - epoch / cfg.epochs
            lr_epoch = (frac * (1 - cfg.lrf) + cfg.lrf) * cfg.lr0
            for j, g in enumerate(opt.param_groups):
                if it <= warm_iters:  # bias LR falls from 0.1, the others rise from 0
                    g["lr"] = float(np.interp(it, [0, warm_iters], [0.1 if j == 2 else 0.0, lr_epoch]))
                    if cfg.optimizer == "sgd":
                        g["momentum"] = float(np.interp(it, [0, warm_iters], [0.8, cfg.momentum]))
                else:
                    g["lr"] = lr_epoch
            idx = order[i * per_rank : (i + 1) * per_rank]
            imgs, targets = _collate([data.sample(epoch, int(k)) for k in idx], cfg.crop)
            with torch.autocast(device.type, enabled=amp):
                loss, items = loss_fn(net(imgs.to(device)), targets.to(device))
            scaler.scale(loss * world).backward()
            scaler.unscale_(opt)
            torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
            scaler.step(opt)
            scaler.update()
            opt.zero_grad(set_to_none=True)
            ema.update(model)
            mloss = (mloss * i + items.cpu()) / (i + 1)
            if rank == 0:
                el = time.time() - t0
                eta = el / (i + 1) * (nb - i - 1)
                log.write(f"\repoch {epoch + 1}/{cfg.epochs} {i + 1}/{nb}  box {mloss[0]:.4f} obj {mloss[1]:.4f} "
                          f"cls {mloss[2]:.4f}  lr {opt.param_groups[1]['lr']:.5f}  {el:.0f}s, epoch ETA {eta:.0f}s")
                log.flush()
        if rank == 0:
            log.write("\n")
            meta = replace(weights.meta_of(ema.ema, names, DEFAULT_INPUT_HW,
                                           f"trained on {spec.root} ({epoch + 1} epochs)"), petiole_sight=sight)
            weights.save(out / "last.pt", ema.ema, meta)
            if (epoch + 1) % cfg.val_every == 0 or epoch + 1 == cfg.epochs:
                from models.val import evaluate

                results = evaluate(ema.ema, val_items[: cfg.val_max], names)
                fit = 0.1 * results["map50"] + 0.9 * results["map50_95"]
                history.append({"epoch": epoch + 1, "loss": mloss.tolist(), **{k: results[k] for k in
                                ("map50", "map50_95")}, "per_class": results["classes"]})
                log.write(f"  val: mAP@0.5 {results['map50']:.3f}  mAP@0.5:0.95 {results['map50_95']:.3f}  "
                          + "  ".join(f"{n} {results['classes'][n]['map50']:.3f}" for n in names) + "\n")
                if fit > best:
                    best = fit
                    weights.save(out / "best.pt", ema.ema, meta)
            _save_checkpoint(ckpt_path, model, ema, opt, epoch, cfg, best, history)
            log.flush()
        if stop_after is not None and epoch + 1 >= stop_after:
            break
    if world > 1:
        torch.distributed.destroy_process_group()
    return results


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="models train")
    p.add_argument("--data", help="data.yaml (YOLO format)")
    p.add_argument("--out", default="runs/train", help="folder for checkpoints and weights")
    p.add_argument("--epochs", type=int, default=30)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--img", type=int, default=320, help="square crop side at the network's input scale")
    p.add_argument("--lr0", type=float, default=None, help="default 0.01 (sgd) or 0.001 (adamw)")
    p.add_argument("--optimizer", choices=("sgd", "adamw"), default="sgd")
    p.add_argument("--weights", help="initial weights (our format), else from scratch")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--val-max", type=int, default=60, help="validation images per epoch")
    p.add_argument("--resume", action="store_true", help="continue OUT/last.ckpt with its settings")
    p.add_argument("--stop-after", type=int, help="end after this epoch (resume later with --resume)")
    args = p.parse_args(argv)
    if not args.resume and not args.data:
        p.error("--data is required unless --resume")
    lr0 = args.lr0 if args.lr0 is not None else (0.01 if args.optimizer == "sgd" else 0.001)
    cfg = TrainConfig(data=args.data or "", out=args.out, epochs=args.epochs, batch=args.batch, crop=args.img,
                      lr0=lr0, optimizer=args.optimizer, seed=args.seed, init=args.weights, val_max=args.val_max,
                      momentum=0.937 if args.optimizer == "sgd" else 0.9)
    if cfg.crop % 32 or not 32 <= cfg.crop <= 2048:
        p.error(f"--img must be a multiple of 32 from 32 to 2048, got {cfg.crop}")
    for name, v in (("--epochs", cfg.epochs), ("--batch", cfg.batch)):
        if v < 1:
            p.error(f"{name} must be at least 1, got {v}")
    res = train(cfg, resume=args.resume, stop_after=args.stop_after)
    print(json.dumps({k: res[k] for k in ("map50", "map50_95", "classes")} if res else {}))
    return 0
