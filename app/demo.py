"""The kinematics demo `python -m app run` gives until the simulated cell exists: the arm's joint
solutions for picking at the belt and sticking into each of the 32 tray cells, chosen as the arm moves."""

from __future__ import annotations

import math
import time

import numpy as np

from app import layout
from app.config import CellConfig
from app.kinematics import ik, traversal
from app.kinematics.fk import fk
from app.kinematics.model import ArmModel


def run(cfg: CellConfig) -> int:
    model = ArmModel.from_config(cfg)
    pick = layout.grasp_pose(0.0, layout.pick_zone_points(cfg, 1, 1)[0])
    q = model.home
    print(f"{model.name}: pick at the belt centre, then each tray cell (pre-insertion 60 mm above, insertion)")
    print(f"{'cell':>4} {'leg':<10} {'J1':>7} {'J2':>7} {'J3':>7} {'J4':>7} {'J5':>7} {'J6':>7}"
          f" {'branch':>6} {'err (m)':>9} {'solve (us)':>10}")
    worst = 0.0
    for i, cell in enumerate(layout.tray_cells(cfg)):
        legs = (("pick", pick), ("pre-insert", layout.insertion_pose(cfg, cell, lift=0.06)),
                ("insert", layout.insertion_pose(cfg, cell)))
        for name, pose in legs:
            t0 = time.perf_counter()
            sols = ik.solve(model, pose, ref=q)
            sel = ik.select(model, sols, q)
            us = (time.perf_counter() - t0) * 1e6
            q = np.array(sel.q)
            err = float(np.linalg.norm(fk(model, q)[:3, 3] - pose[:3, 3]))
            worst = max(worst, err)
            print(f"{i:>4} {name:<10} " + " ".join(f"{math.degrees(v):7.1f}" for v in q)
                  + f" {sel.branch:>6} {err:9.1e} {us:10.1f}")
    rep = traversal.traverse(model, [p for _, p in traversal.default_targets(cfg)])
    print()
    print(traversal.format_report(rep))
    print(f"\nall {cfg.tray.rows * cfg.tray.cols} cells reachable; worst position round trip {worst:.1e} m")
    return 0
