"""python -m app bench feed: the twin's feeder alone, its belt never stopped: how often it lays a cutting and a fit
one, the pace no cell on that feed can beat (the feeder lays nothing while the belt stands). One JSON object."""

from __future__ import annotations

import argparse
import json

import numpy as np

from app import config
from app.cell import report
from app.sim import cell
from app.sim.plant import world_config
from app.sim.world import World


def main(argv: list[str], config_path: str | None = None) -> int:
    p = argparse.ArgumentParser(prog="app bench feed")
    p.add_argument("--seconds", type=float, default=300.0, help="of belt at full speed per seed (default 300)")
    p.add_argument("--seeds", type=int, default=8)
    p.add_argument("--unfit", type=float, default=cell.SimConfig.unfit, metavar="SHARE")
    args = p.parse_args(argv)
    if args.seconds <= 0 or args.seeds < 1:
        p.error("--seconds must be positive and --seeds at least 1")
    if not 0 <= args.unfit <= 1:
        p.error("--unfit: a share, 0 to 1")
    cfg = config.load(config_path)
    if cfg.belt.speed <= 0:
        p.error("[layout.belt] speed is 0: the feeder lays by the belt's travel, and a standing belt has none")
    out = {"belt_speed": cfg.belt.speed}
    for name, disordered in (("ordered", False), ("disordered", True)):
        out[name] = feed(cfg, cell.SimConfig(disordered=disordered, unfit=args.unfit), args.seconds, args.seeds)
    print(json.dumps(out))
    return 0


def feed(cfg: config.CellConfig, sc: cell.SimConfig, seconds: float, seeds: int) -> dict:
    """The feed's figures over `seeds` runs of `seconds` of belt each."""
    runs = []
    for seed in range(seeds):
        w = World(cfg, world_config(cfg, sc), np.random.default_rng(seed + 1))
        w.feed(1_000_000)
        w.set_belt(0.0, True)
        w.advance(seconds)
        runs.append((w.fed, len(w.unfit), w.lays, len(set(w.unfit) - w.laid_unfit), w.lay_travel() or 0.0))
    laid, unfit, lays, chance = (sum(r[k] for r in runs) for k in range(4))
    travel = sum(r[4] * (r[2] - 1) for r in runs) / max(1, sum(r[2] - 1 for r in runs))
    f = report.feed_figures(laid, unfit, lays, travel, cfg.belt.speed, chance)
    f["unfit_share"] = unfit / laid if laid else None
    f["laid_unfit_share"] = (unfit - chance) / laid if laid else None
    f["unfit_share_min"] = min(u / n for n, u, *_ in runs)
    f["unfit_share_max"] = max(u / n for n, u, *_ in runs)
    return f
