"""The cell's figures beside the paper's (Tables 6–8), for people; the JSON keys for scripts."""

from __future__ import annotations

import math

# Su et al. 2024, Tables 6–8: means over 10 groups.
PAPER = {
    "cycle_s": 14.787, "grasp_s": 6.803, "insert_s": 5.104, "other_s": 14.787 * 0.1947,
    "grasp_err_mm": {"x": 2.33, "y": 2.38}, "insert_err_mm": {"x": 2.21, "y": 2.25, "z": 2.05},
    "depth_ok_pct": 88.0, "vertical_ok_pct": 92.0, "missed_pct": 5.0, "damage_pct": 2.0,
    "per_hour": 3600 / 14.787,
}

ROWS = [
    ("time per cutting (s)", "cycle_s", None),
    ("  recognise + grasp (s)", "grasp_s", None),
    ("  insertion (s)", "insert_s", None),
    ("  computation and transfer (s)", "other_s", None),
    ("grasp error |ΔX| (mm)", "grasp_err_mm", "x"),
    ("grasp error |ΔY| (mm)", "grasp_err_mm", "y"),
    ("grasp error |ΔZ| (mm)", "grasp_err_mm", "z"),
    ("insertion error |ΔX| (mm)", "insert_err_mm", "x"),
    ("insertion error |ΔY| (mm)", "insert_err_mm", "y"),
    ("insertion error |ΔZ| (mm)", "insert_err_mm", "z"),
    ("depth qualified (%)", "depth_ok_pct", None),
    ("verticality (%)", "vertical_ok_pct", None),
    ("missed (%)", "missed_pct", None),
    ("root damage (%)", "damage_pct", None),
    ("cuttings per hour", "per_hour", None),
    ("lower bound per cutting (s)", "lower_bound_s", None),
]


def _get(d: dict, key: str, sub: str | None) -> float | None:
    v = d.get(key)
    if sub is not None:
        v = v.get(sub) if isinstance(v, dict) else None
    return v if isinstance(v, (int, float)) and not (isinstance(v, float) and math.isnan(v)) else None


def table(report: dict, title: str = "simulated cell") -> str:
    lines = [f"{'':34} {'paper':>9} {'ours':>9}", f"{'':34} {'':>9} {title[:9]:>9}"]
    for label, key, sub in ROWS:
        p, o = _get(PAPER, key, sub), _get(report, key, sub)
        ps = f"{p:9.2f}" if p is not None else f"{'–':>9}"
        os_ = f"{o:9.2f}" if o is not None else f"{'–':>9}"
        lines.append(f"{label:34} {ps} {os_}")
    handled, planted = report.get("handled", 0), report.get("planted", 0)
    lines.append(f"{'cuttings handled / planted':34} {'':>9} {handled:>4}/{planted:<4}")
    if "passed_unpicked" in report:
        lines.append(f"{'left the belt unstuck':34} {'':>9} {report['passed_unpicked']:>9}")
    return "\n".join(lines)
