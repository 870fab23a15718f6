"""python -m app bench cell: the standard 32-cutting tray on the simulated cell; the report as one JSON object.

Lockstep on simulated time by default (deterministic for a seed); `--threaded` runs the composition the
service ships, on the twin in real time (the report adds `wall_s` and the world's rate against real time)."""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from app import config


def main(argv: list[str], config_path: str | None = None) -> int:
    p = argparse.ArgumentParser(prog="app bench cell")
    p.add_argument("--cuttings", type=int, default=32)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--disordered", action="store_true")
    p.add_argument("--weights", default=None)
    p.add_argument("--threaded", action="store_true", help="the service's threads in real time, not lockstep")
    args = p.parse_args(argv)
    from app.sim import cell
    from app.usage import open_detector

    cfg = config.load(config_path)
    det = open_detector(args.weights)
    with tempfile.TemporaryDirectory() as tmp:
        rep = cell.run(cfg, det, cell.SimConfig(cuttings=args.cuttings, seed=args.seed, disordered=args.disordered),
                       Path(tmp), progress=False, threaded=args.threaded)
    print(json.dumps(rep))
    return 0
