"""python -m app bench cell: the standard 32-cutting tray on the simulated cell; the report as one JSON object.

Lockstep on simulated time by default (deterministic for a seed); `--threaded` runs the composition the
service ships, on the twin in real time (the report adds `wall_s` and the world's rate against real time)."""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from app import config
from app.sim import cell


def main(argv: list[str], config_path: str | None = None) -> int:
    p = argparse.ArgumentParser(prog="app bench cell")
    p.add_argument("--cuttings", type=int, default=32)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--disordered", action="store_true")
    p.add_argument("--weights", default=None)
    p.add_argument("--threaded", action="store_true", help="the service's threads in real time, not lockstep")
    p.add_argument("--feed-gap", default=None, metavar="LO,HI",
                   help="ordered: m of clear belt between one cutting's extent and the next's (default 0.02,0.08); "
                        "disordered: m from one petiole to the next (default 0.08,0.16)")
    p.add_argument("--unfit", type=float, default=cell.SimConfig.unfit, metavar="SHARE",
                   help="share of the feed that is unfit: too short, too long, broken, crossed pairs (default 0.1)")
    p.add_argument("--grasp", choices=("track", "stop"), default=None,
                   help="[motion] grasp: ride the belt as the jaws close, or stop it for each grasp (default: the "
                        "configuration's)")
    args = p.parse_args(argv)
    if not 0 <= args.unfit <= 1:
        p.error("--unfit: a share, 0 to 1")
    gap = cell.SimConfig.feed_gap if args.disordered else cell.SimConfig.feed_clear
    if args.feed_gap:
        try:
            lo, hi = (float(v) for v in args.feed_gap.split(","))
        except ValueError:
            p.error("--feed-gap: two numbers, LO,HI (m)")
        if not 0 < lo <= hi:
            p.error("--feed-gap: 0 < LO <= HI")
        gap = (lo, hi)
    from app.usage import open_detector

    cfg = config.load(config_path)
    if args.grasp:
        cfg = cfg.with_keys("motion", grasp=args.grasp)
    det = open_detector(args.weights)
    with tempfile.TemporaryDirectory() as tmp:
        rep = cell.run(cfg, det, cell.SimConfig(cuttings=args.cuttings, seed=args.seed, disordered=args.disordered,
                                              unfit=args.unfit,
                                              **{"feed_gap" if args.disordered else "feed_clear": gap}),
                       Path(tmp), progress=False, threaded=args.threaded)
    print(json.dumps(rep))
    return 0
