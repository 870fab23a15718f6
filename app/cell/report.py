"""The cell's figures beside the paper's (Tables 6–8), for people; the JSON keys for scripts."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np

from app import layout
from app.cell.values import CuttingRecord
from app.config import CellConfig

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
    ("  its mean, signed: ΔX (mm)", "grasp_bias_mm", "x"),
    ("  its mean, signed: ΔY (mm)", "grasp_bias_mm", "y"),
    ("insertion error |ΔX| (mm)", "insert_err_mm", "x"),
    ("insertion error |ΔY| (mm)", "insert_err_mm", "y"),
    ("insertion error |ΔZ| (mm)", "insert_err_mm", "z"),
    ("depth qualified (%)", "depth_ok_pct", None),
    ("  cell's depth error, mean (mm)", "depth_err_cell_mm", "mean"),
    ("  cell's depth error, σ (mm)", "depth_err_cell_mm", "sigma"),
    ("verticality (%)", "vertical_ok_pct", None),
    ("missed (%)", "missed_pct", None),
    ("root damage (%)", "damage_pct", None),
    ("cuttings per hour", "per_hour", None),
    ("lower bound per cutting (s)", "lower_bound_s", None),
    ("  joints only (s)", "lower_bound_joint_s", None),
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
    if "passed_unpicked_fit" in report:
        lines.append(f"{'  fit, with nothing said of them':34} {'':>9} {report['passed_unpicked_fit']:>9}")
    if report.get("moving_grasp_share") is not None:
        lines.append(f"{'grasps on a moving belt (%)':34} {'':>9} {100 * report['moving_grasp_share']:9.2f}")
    if "belt_stops" in report:
        lines.append(f"{'belt stops':34} {'':>9} {report['belt_stops']:>9}")
    for why, n in sorted(report.get("refused", {}).items()):
        lines.append(f"{'  refused: ' + why:34} {'':>9} {n:>9}")
    if report.get("rejected"):
        lines.append(f"{'graded out (the reject bin)':34} {'':>9} {report['rejected']:>9}")
        for why, n in sorted(report.get("rejected_by_reason", {}).items()):
            lines.append(f"{'  ' + why:34} {'':>9} {n:>9}")
    g = report.get("grading")
    if g and g.get("precision") is not None:
        lines.append(f"{'grading precision / recall':34} {'':>9} {g['precision']:>4.2f}/{g['recall'] or 0:<4.2f}")
    return "\n".join(lines)


def figures(records: list[CuttingRecord], results: list[dict], cfg: CellConfig, t_end: float,
            passed: int = 0, refused: dict[int, str] | None = None, rejected: dict[int, str] | None = None) -> dict:
    """The cell's figures from its cutting records and, per insertion, what the medium got (the twin's truth:
    depth, inclination, damage, where the cut end went); t_end is the run's length in the plant's time."""
    # Per cutting, its last attempt: one missed and then gone for again and stuck is stuck.
    last = {r.track: r for r in records}
    tries = Counter(r.track for r in records)
    done = sorted((r for r in last.values() if r.outcome == "planted"), key=lambda r: r.t_end)
    n = len(last)
    ends = [r.t_end for r in done]
    cycles = np.diff([records[0].t_start, *ends]) if done else np.array([])
    depth_ok = [stuck_r["depth_ok"] for stuck_r in results]
    cell_err = [r["depth_cell_m"] - cfg.insertion.depth for r in results if "depth_cell_m" in r]
    vert_ok = [stuck_r["vertical_ok"] for stuck_r in results]
    damaged = [stuck_r["damaged"] for stuck_r in results]
    signed = np.array([r["grasp_error"] for r in results], dtype=float).reshape(-1, 3)
    grasp_err = np.abs(signed)
    lb = [r.lower_bound_s for r in done if math.isfinite(r.lower_bound_s)]
    lb_joint = [r.lower_bound_joint_s for r in done if math.isfinite(r.lower_bound_joint_s)]
    # Insertion error: where the cut end went against the nearest cell centre at the configured depth.
    cells = layout.tray_cells(cfg)
    ins_err = []
    for r in results:
        e = np.array(r["stem_end_xyz"])
        c = cells[int(np.argmin(np.linalg.norm(cells[:, :2] - e[:2], axis=1)))]
        ins_err.append(np.abs(e - (c - np.array([0.0, 0.0, cfg.insertion.depth]))))
    ins_err = np.array(ins_err).reshape(-1, 3)
    grasp_s = [r.t_grasp - r.t_start for r in done]
    insert_s = [r.t_insert - r.t_grasp for r in done]
    cycle_s = float(np.mean(cycles)) if len(cycles) else math.nan
    out = {
        "cycle_s": cycle_s,
        "grasp_s": float(np.mean(grasp_s)) if grasp_s else math.nan,
        "insert_s": float(np.mean(insert_s)) if insert_s else math.nan,
        "other_s": cycle_s - (float(np.mean(grasp_s)) + float(np.mean(insert_s))) if grasp_s else math.nan,
        "grasp_err_mm": {k: 1000 * float(grasp_err[:, i].mean()) if len(grasp_err) else math.nan
                         for i, k in enumerate("xyz")},
        # The mean with its sign: a bias (the camera's calibration, the detector's box against the petiole)
        # beside the scatter
        "grasp_bias_mm": {k: 1000 * float(signed[:, i].mean()) if len(signed) else math.nan
                          for i, k in enumerate("xyz")},
        "insert_err_mm": {k: 1000 * float(ins_err[:, i].mean()) if len(ins_err) else math.nan
                          for i, k in enumerate("xyz")},
        "depth_ok_pct": 100.0 * float(np.mean(depth_ok)) if depth_ok else math.nan,
        "vertical_ok_pct": 100.0 * float(np.mean(vert_ok)) if vert_ok else math.nan,
        # Missed: every cutting the cell went for and did not stick (jaws closed on nothing, or it fell).
        "missed_pct": 100.0 * (n - len(done)) / n if n else math.nan,
        "damage_pct": 100.0 * float(np.mean(damaged)) if damaged else math.nan,
        "per_hour": 3600.0 / cycle_s if cycle_s and math.isfinite(cycle_s) else 0.0,
        "lower_bound_s": float(np.mean(lb)) if lb else math.nan,
        "lower_bound_joint_s": float(np.mean(lb_joint)) if lb_joint else math.nan,
        "planted": len(done),
        "handled": n,
        "retried": sum(k > 1 for k in tries.values()),  # cuttings gone for again after a miss
        # Cuttings that left the belt without reaching the tray: off its end, or taken away by hand from a
        # stopped belt; the ones never gone for and the ones whose grasp missed.
        "passed_unpicked": passed,
        # The cuttings the cell let go past the pick zone, by why it refused each (as the cell saw them).
        "refused": dict(Counter((refused or {}).values())),
        # The cuttings grading rejected (app.cell.grading): they rode off into the reject bin.
        "rejected": len(rejected or {}),
        "rejected_by_reason": dict(Counter((rejected or {}).values())),
        "sim_time_s": t_end,
        "depths_mm": [1000 * r["depth_m"] for r in results],
        # The cell's own depth error: where its pose put the cut end against the target depth, the medium's
        # give left out (the twin's truth).
        "depth_err_cell_mm": {"mean": 1000 * float(np.mean(cell_err)) if cell_err else math.nan,
                              "sigma": 1000 * float(np.std(cell_err)) if cell_err else math.nan},
    }
    return out


def feed_figures(laid: int, unfit: int, lays: int, lay_travel: float | None, speed: float, chance: int = 0) -> dict:
    """What the twin's feeder supplied: cuttings laid, unfit (its truth: laid so, or touching another as laid, of
    which `chance` touched by chance, apart from the feeder's unfit share) and
    the times it laid (a crossed pair is two cuttings at once); the belt's seconds at full speed per lay (the belt's
    travel per lay, `lay_travel` m, over its speed) and per fit cutting: in the long run no cell on this feed
    sticks fit cuttings faster, since the feeder lays nothing while the belt stands. A belt that never runs (speed
    0: a person lays each cutting in the pick zone) has neither (None)."""
    out = {"laid": laid, "unfit": unfit, "touching_by_chance": chance, "lays": lays}
    if speed <= 0 or lay_travel is None:
        return out | {"lay_s": None, "fit_s": None}
    lay_s = lay_travel / speed
    fit = laid - unfit
    return out | {"lay_s": lay_s,
            "fit_s": lay_s * lays / fit if fit > 0 else math.inf}


def fate_figures(unfit: dict[int, str], fell: set[int], fates: dict[int, tuple[str, str]],
                 grasps: list[tuple[bool, bool]]) -> dict:
    """Against the twin's truth: fit cuttings that rode off the belt unstuck with nothing said of them
    (`passed_unpicked_fit`), those the cell refused, by reason, and of the jaws' closes the share made on a moving
    belt (`moving_grasp_share`; `grasps` per close: on a moving belt, a cutting held)."""
    fit_fell = [i for i in fell if i not in unfit]
    refused: dict[str, int] = {}
    for i in fit_fell:
        what, why = fates.get(i, ("", ""))
        if what == "refused":
            refused[why] = refused.get(why, 0) + 1
    return {"passed_unpicked_fit": sum(1 for i in fit_fell if i not in fates), "refused_fit": refused,
            "grasps": len(grasps),
            "moving_grasp_share": sum(m for m, _ in grasps) / len(grasps) if grasps else None}


# The twin's kinds of unfit cutting, per reason grading gives (app.cell.grading.REASONS).
KIND_OF = {"too short": "short", "too long": "long", "bent": "broken", "no cut end": "broken", "crossed": "crossed",
           "faint": "faint"}


def grading_figures(unfit: dict[int, str], planted: set[int], fell: set[int],
                    fates: dict[int, tuple[str, str]]) -> dict:
    """Grading against the twin's truth, over the cuttings whose trip ended (stuck, or ridden off the belt):
    precision (of those rejected, the share unfit) and recall (of those unfit, the share rejected), overall and per
    kind of unfit (a rejection counts for a kind where its reason names that kind). An unfit cutting that rode off
    with nothing said of it counts against recall; `unaccounted` counts the cuttings that did (no track of the cell
    left the zone at their place)."""
    known = planted | fell
    bad = {i for i in known if i in unfit}
    rejected = {i: KIND_OF.get(why, why) for i, (what, why) in fates.items() if what == "rejected" and i in known}

    def share(num: int, den: int) -> float | None:
        return num / den if den else None

    out = {"judged": len(known), "unfit": len(bad), "rejected": len(rejected),
           "precision": share(sum(i in unfit for i in rejected), len(rejected)),
           "recall": share(sum(i in rejected for i in bad), len(bad)),
           "unfit_stuck": sorted(unfit[i] for i in bad & planted),
           "unaccounted": sorted(unfit.get(i, "fit") for i in fell - set(fates)), "by_kind": {}}
    for kind in sorted(set(unfit[i] for i in bad) | set(rejected.values())):
        said = [i for i, k in rejected.items() if k == kind]
        are = [i for i in bad if unfit[i] == kind]
        out["by_kind"][kind] = {"unfit": len(are), "rejected": len(said),
                                "precision": share(sum(unfit.get(i) == kind for i in said), len(said)),
                                "recall": share(sum(rejected.get(i) == kind for i in are), len(are))}
    # Per true kind (fit or the twin's unfit kind), what became of it: stuck, rejected for a reason in words, refused
    # (for where it lay or how sure the cell was), or nothing said (rode off unaccounted). Runs pool by adding these.
    confusion: dict[str, dict[str, int]] = {}
    for i in sorted(known):
        what, why = fates.get(i, ("", ""))
        fate = ("stuck" if i in planted else why if what == "rejected" else "refused" if what == "refused"
                else "unaccounted")
        row = confusion.setdefault(unfit.get(i, "fit"), {})
        row[fate] = row.get(fate, 0) + 1
    out["confusion"] = confusion
    return out


def grading_pooled(confusion: dict[str, dict[str, int]]) -> dict:
    """Grading's figures from a confusion (grading_figures', or several runs' added): precision and recall overall;
    per reason the cell gives, its precision (of those rejected so, the share of the kind it names); per true kind,
    its recall (of those, the share rejected for a reason naming that kind)."""
    def share(num: int, den: int) -> float | None:
        return num / den if den else None

    reasons = sorted({f for row in confusion.values() for f in row if f in KIND_OF})
    rejected = {r: sum(row.get(r, 0) for row in confusion.values()) for r in reasons}
    unfit = {k: sum(row.values()) for k, row in confusion.items() if k != "fit"}
    fit_rejected = sum(confusion.get("fit", {}).get(r, 0) for r in reasons)
    return {"precision": share(sum(rejected.values()) - fit_rejected, sum(rejected.values())),
            "recall": share(sum(confusion[k].get(r, 0) for k in unfit for r in reasons), sum(unfit.values())),
            "by_reason": {r: {"rejected": n, "precision": share(confusion.get(KIND_OF[r], {}).get(r, 0), n)}
                          for r, n in rejected.items()},
            "by_kind": {k: {"cases": n, "recall": share(sum(confusion[k].get(r, 0) for r in reasons
                                                            if KIND_OF[r] == k), n)}
                        for k, n in sorted(unfit.items())}}
