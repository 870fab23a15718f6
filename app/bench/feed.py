"""python -m app bench feed: the twin's feeder alone, its belt never stopped: how often it lays a cutting and a fit
one, the pace no cell on that feed can beat (the feeder lays nothing while the belt stands). One JSON object."""

from __future__ import annotations

import argparse
import json
import statistics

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
    p.add_argument("--disordered", action="store_true")
    p.add_argument("--unfit", type=float, default=cell.SimConfig.unfit, metavar="SHARE")
    args = p.parse_args(argv)
    if args.seconds <= 0 or args.seeds < 1:
        p.error("--seconds must be positive and --seeds at least 1")
    cfg = config.load(config_path)
    if cfg.belt.speed <= 0:
        p.error("[layout.belt] speed is 0: the feeder lays by the belt's travel, and a standing belt has none")
    sc = cell.SimConfig(disordered=args.disordered, unfit=args.unfit)
    shares = []
    for seed in range(args.seeds):
        w = World(cfg, world_config(cfg, sc), np.random.default_rng(seed + 1))
        w.feed(1_000_000)
        w.set_belt(0.0, True)
        w.advance(args.seconds)
        shares.append((w.fed, len(w.unfit), w.lays))
    laid, unfit, lays = (sum(r[k] for r in shares) for k in range(3))
    f = report.feed_figures(laid, unfit, lays, sc.feed_gap, cfg.belt.speed)
    f["unfit_share"] = unfit / laid if laid else None
    f["unfit_share_min"] = min(u / n for n, u, _ in shares)
    f["unfit_share_max"] = max(u / n for n, u, _ in shares)
    f["lay_s_measured"] = statistics.median(args.seconds / k for _, _, k in shares)
    print(json.dumps(f))
    return 0
