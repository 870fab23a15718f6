"""The paper's multi-target traversal (section 3.1, eq. 14): how often each IK branch leaves the joint
ranges over the cell's real targets, against the nearest-solution selection.

Mutation rate M = T_M / (T_M + F_M): T_M targets where the branch's solution violates a joint range (or
does not exist), F_M targets where it is valid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app import layout
from app.config import CellConfig
from app.kinematics import ik
from app.kinematics.model import ArmModel

BRANCH_NAMES = {b: ("back" if b & 1 else "front") + "/" + ("elbow-down" if b & 2 else "elbow-up") + "/"
                + ("flip" if b & 4 else "no-flip") for b in range(8)}


@dataclass(frozen=True)
class TraversalReport:
    targets: int
    branch_mutation: dict[int, float]  # branch → M
    selection_mutation: float  # targets with no valid solution at all, over all targets
    selection_branch_changes: int  # consecutive targets whose selected branch differs
    selected_branches: list[int]


def default_targets(cfg: CellConfig) -> list[tuple[str, np.ndarray]]:
    """The cell's work in the order it is done: pick (3 × 3 grid over the pick zone, cuttings along the
    belt), then the next tray cell, for all 32 cells."""
    picks = layout.pick_zone_points(cfg)
    out = []
    for i, cell in enumerate(layout.tray_cells(cfg)):
        out.append((f"pick {i % len(picks)}", layout.grasp_pose(0.0, picks[i % len(picks)])))
        out.append((f"cell {i}", layout.insertion_pose(cfg, cell)))
    return out


def traverse(model: ArmModel, poses: list[np.ndarray], start: np.ndarray | None = None) -> TraversalReport:
    """Solve every target with every branch, and with the selection that follows the arm from `start`."""
    bad = dict.fromkeys(range(8), 0)
    current = model.home if start is None else np.asarray(start, dtype=float)
    failures, changes, chosen = 0, 0, []
    for pose in poses:
        try:
            sols = ik.solve(model, pose, ref=current)
        except ik.Unreachable:
            sols = []
        ok_branches = {s.branch for s in sols if s.within_limits}
        for b in range(8):
            bad[b] += b not in ok_branches
        try:
            sel = ik.select(model, sols, current) if sols else None
        except ik.OutOfLimits:
            sel = None
        if sel is None:
            failures += 1
            continue
        if chosen and chosen[-1] != sel.branch:
            changes += 1
        chosen.append(sel.branch)
        current = np.array(sel.q)
    n = len(poses)
    return TraversalReport(
        targets=n,
        branch_mutation={b: bad[b] / n for b in range(8)},
        selection_mutation=failures / n,
        selection_branch_changes=changes,
        selected_branches=chosen,
    )


def format_report(rep: TraversalReport) -> str:
    lines = [f"Multi-target traversal over {rep.targets} targets (mutation rate M = T_M / (T_M + F_M))",
             f"{'branch':>6}  {'name':<28} {'M (%)':>7}"]
    for b, m in rep.branch_mutation.items():
        lines.append(f"{b:>6}  {BRANCH_NAMES[b]:<28} {100 * m:7.1f}")
    lines.append(f"{'nearest selection':>36} {100 * rep.selection_mutation:7.1f}"
                 f"   ({rep.selection_branch_changes} branch changes)")
    lines.append("paper, Table 4: SD-H 12.5 %, MD-H 5.0 %")
    return "\n".join(lines)
