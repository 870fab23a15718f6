"""python -m app bench plan: the standard move of the default cell (belt pick → lift → above a tray cell →
inserted) planned by every method; compute time of the improved swarm (and whether its C kernel ran);
convergence against the optimum."""

from __future__ import annotations

import argparse
import json
import statistics

import numpy as np

from app import config
from app.kinematics.model import ArmModel
from app.planning import moves, planner, poly353
from app.planning.pso import SwarmSettings


def iterations_to(history: np.ndarray, target: float) -> int | None:
    hit = np.flatnonzero(history <= target)
    return int(hit[0]) + 1 if hit.size else None


def main(argv: list[str], config_path: str | None = None) -> int:
    p = argparse.ArgumentParser(prog="app bench plan")
    p.add_argument("--repeats", type=int, default=7, help="timed runs of the improved swarm")
    args = p.parse_args(argv)
    cfg = config.load(config_path)
    model = ArmModel.from_config(cfg)
    w = moves.standard_move(cfg, model)
    plans = {m: planner.plan(model, w, m) for m in planner.METHODS}
    times = [planner.plan(model, w, "pso", settings=SwarmSettings(seed=k)).compute_s for k in range(args.repeats)]
    opt = plans["optimum"].duration
    checks = {m: planner.check(model, pl.trajectory, w) for m, pl in plans.items()}
    out = {
        "pso_ms": statistics.median(times) * 1e3,
        "plan_kernel": poly353.KERNEL,  # "c": the compiled kernel ran the swarm (app.build)
        "pso_duration_s": plans["pso"].duration,
        "pso_basic_duration_s": plans["pso-basic"].duration,
        "pso_printed_duration_s": plans["pso-printed"].duration,
        "optimum_duration_s": opt,
        "ruckig_duration_s": plans["ruckig"].duration,
        "topp_duration_s": plans["topp"].duration,
        "conventional_duration_s": plans["conventional"].duration,
        "pso_gap_pct": 100.0 * (plans["pso"].duration / opt - 1.0),
        "pso_iterations_to_1pct": iterations_to(plans["pso"].history, 1.01 * opt),
        "pso_basic_iterations_to_1pct": iterations_to(plans["pso-basic"].history, 1.01 * opt),
        "pso_printed_iterations_to_1pct": iterations_to(plans["pso-printed"].history, 1.01 * opt),
        "max_vel_ratio": max(c.max_vel_ratio for c in checks.values()),
        "max_acc_ratio": max(c.max_acc_ratio for c in checks.values()),
        "max_tcp_ratio": max(c.max_tcp_ratio for c in checks.values()),
    }
    print(json.dumps(out))
    return 0
