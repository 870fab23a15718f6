"""python -m app bench pool RUN.json ...: the reports of several `bench cell` runs (each one JSON object) as one:
each run's headline figures, and the figures pooled over the cuttings of all of them (missed, depth, vertical,
damage, grading's precision and recall per reason and per kind from the runs' confusions added up)."""

from __future__ import annotations

import argparse
import json
import math
from collections import Counter
from pathlib import Path

from app.cell.report import grading_pooled
from app.errors import UsageError


def _load(path: str) -> dict:
    try:
        rep = json.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as e:
        raise UsageError(f"app bench pool: {path}: {e.strerror or e}") from None
    except ValueError as e:
        raise UsageError(f"app bench pool: {path}: not a bench cell report (JSON: {e})") from None
    if not isinstance(rep, dict) or not {"cycle_s", "planted", "handled"} <= rep.keys():
        raise UsageError(f"app bench pool: {path}: not a bench cell report (no cycle_s, planted, handled); "
                         "give the JSON that `python -m app bench cell` prints")
    return rep


def _ratio(a: float, b: float) -> float | None:
    return a / b if b and math.isfinite(a) and math.isfinite(b) else None


def pool(reports: dict[str, dict]) -> dict:
    """The runs' figures, by name, and pooled over their cuttings."""
    runs = {}
    for name, r in reports.items():
        runs[name] = {"cycle_s": r["cycle_s"], "x_lower_bound": _ratio(r["cycle_s"], r.get("lower_bound_s", math.nan)),
                      "missed": r["handled"] - r["planted"], "handled": r["handled"],
                      "grasp_err_mm": r.get("grasp_err_mm"), "grasp_bias_mm": r.get("grasp_bias_mm"),
                      "depth_ok_pct": r.get("depth_ok_pct"), "depth_err_cell_mm": r.get("depth_err_cell_mm"),
                      "vertical_ok_pct": r.get("vertical_ok_pct"), "belt_stops": r.get("belt_stops"),
                      "moving_grasp_share": r.get("moving_grasp_share"),
                      "passed_unpicked_fit": r.get("passed_unpicked_fit"), "fault": r.get("fault")}
    planted = sum(r["planted"] for r in reports.values())
    handled = sum(r["handled"] for r in reports.values())

    def pooled_pct(key: str) -> float | None:
        # each run's share is of its stuck cuttings
        got = [(r[key], r["planted"]) for r in reports.values() if r.get(key) is not None and r["planted"]]
        n = sum(p for _, p in got)
        return sum(v * p for v, p in got) / n if n else None

    confusion: dict[str, Counter] = {}
    for r in reports.values():
        for kind, row in (r.get("grading") or {}).get("confusion", {}).items():
            confusion.setdefault(kind, Counter()).update(row)
    refused = sum((Counter(r.get("refused_fit") or {}) for r in reports.values()), Counter())
    return {"runs": runs,
            "pooled": {"runs": len(reports), "handled": handled, "planted": planted,
                       "missed_pct": 100.0 * (handled - planted) / handled if handled else None,
                       "depth_ok_pct": pooled_pct("depth_ok_pct"), "vertical_ok_pct": pooled_pct("vertical_ok_pct"),
                       "damage_pct": pooled_pct("damage_pct"),
                       "passed_unpicked_fit": sum(r.get("passed_unpicked_fit") or 0 for r in reports.values()),
                       "refused_fit": dict(refused),
                       "cycle_s_max": max(r["cycle_s"] for r in reports.values()),
                       "grading": grading_pooled({k: dict(v) for k, v in confusion.items()}),
                       "confusion": {k: dict(v) for k, v in confusion.items()}}}


def main(argv: list[str], config_path: str | None = None) -> int:
    p = argparse.ArgumentParser(prog="app bench pool")
    p.add_argument("reports", nargs="+", metavar="RUN.json", help="the JSON of `python -m app bench cell` runs")
    args = p.parse_args(argv)
    print(json.dumps(pool({path: _load(path) for path in args.reports})))
    return 0
