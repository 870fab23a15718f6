"""What the operator is shown, derived from the cell's own state: the tray's map, the figures of this tray and
this shift, a fault in words to act on, the last events. Pure functions over the cycle's records and the
loop's status; the service publishes them in its one status (ctl status --json and the panel alike)."""

from __future__ import annotations

import math
import re
from collections import Counter
from collections.abc import Sequence

from app.cell.values import CuttingRecord
from app.config import CellConfig
from app.control.supervisor import Fault, FaultKind

ADVICE = {
    FaultKind.ESTOP: "the emergency stop is pressed: clear the cell, release it, then Reset",
    FaultKind.HEARTBEAT: "{who} lost its heartbeat: check the drive's CAN cable and its power, then Reset",
    FaultKind.FEEDBACK_LOST: "{who} stopped sending its position: check its CAN cable, then Reset",
    FaultKind.DRIVE_FAULT: "{who} is in fault: read the code on the drive's display, clear its cause, then Reset",
    FaultKind.EMCY: "{who} reported an error: read the code on the drive's display, then Reset",
    FaultKind.FOLLOWING_ERROR: "{who} could not follow its path (blocked, or a cutting or a hand in the way): "
                               "clear the arm's way, then Reset",
    FaultKind.MISSED_DEADLINES: "the controller fell behind its 250 Hz stream: the Jetson is overloaded; Reset, "
                                "and call service if it recurs",
    FaultKind.BUS_OFF: "the CAN bus went off (a cable, a terminator or noise): check the bus, then Reset",
    FaultKind.INVALID_SETPOINT: "the cell refused a motion it planned: Reset; call service if it recurs",
    FaultKind.ENABLE_TIMEOUT: "the drives did not enable: check their power and the e-stop chain, then Reset",
    FaultKind.STOP_REQUEST: "the cell stopped itself ({why}): Reset once the cause is cleared",
}


def fault_advice(fault: Fault | None, nodes: Sequence[int] = ()) -> str:
    """A fault in words an operator can act on; "" without one."""
    if fault is None:
        return ""
    who = "a drive"
    io = "I/O node" in fault.message
    if io:
        who = "the I/O node"
    elif m := re.search(r"joint (\d)", fault.message):
        who = f"joint {m.group(1)}"
    elif m := re.search(r"node (\d+)", fault.message):
        node = int(m.group(1))
        who = f"joint {list(nodes).index(node) + 1}" if node in nodes else f"node {node}"
    if io and fault.kind is FaultKind.FEEDBACK_LOST:
        text = ("the I/O node stopped sending its inputs (valves, e-stop chain): check its CAN cable and power, "
                "then Reset")
    else:
        text = ADVICE.get(fault.kind, "{why}: Reset; call service if it recurs").format(who=who, why=fault.message)
    return text[:1].upper() + text[1:]

def depth_qualified(stem_length_sigma: float | None, cfg: CellConfig) -> bool:
    """The cell's own judgement of a planted cutting's depth: the length it measured was certain enough (2σ) to
    put the cut end inside the configured depth range."""
    ins = cfg.insertion
    margin = min(ins.depth - ins.depth_range[0], ins.depth_range[1] - ins.depth)
    return stem_length_sigma is not None and math.isfinite(stem_length_sigma) and 2 * stem_length_sigma <= margin


def figures(records: Sequence[CuttingRecord], rejected: Sequence[str], cfg: CellConfig) -> dict:
    """Cuttings an hour, depth qualified, upright, missed over `records` (a tray's or a shift's), and those graded
    out in it (`rejected`: each one's reason), counted and by reason.
    The hour's rate is over the work done: from the first cutting's start to the last one's end, so a pause
    does not lower it and the figures change only as cuttings end.

    The cell judges its own work where it cannot see into the medium: a cutting counts as depth qualified where
    the length it measured was certain enough (2σ) to put the cut end inside the configured depth range, and
    upright where the inclination it planned lies inside the configured range."""
    last = {r.track: r for r in records}  # a miss gone for again and stuck is stuck
    planted = [r for r in last.values() if r.outcome == "planted"]
    ins = cfg.insertion
    depth_ok = [depth_qualified(r.stem_length_sigma, cfg) for r in planted]
    upright = [ins.inclination_range[0] - 1e-6 <= r.inclination <= ins.inclination_range[1] + 1e-6 for r in planted]
    t0 = min((r.t_start for r in records), default=math.nan)
    t1 = max((r.t_end for r in planted), default=math.nan)
    hours = (t1 - t0) / 3600 if math.isfinite(t0) and math.isfinite(t1) else 0.0

    def pct(v: list[bool]) -> float | None:
        return round(100 * sum(v) / len(v), 1) if v else None

    return {
        "planted": len(planted),
        "per_hour": round(len(planted) / hours) if hours > 0 and planted else None,
        "depth_ok_pct": pct(depth_ok),
        "upright_pct": pct(upright),
        "missed_pct": round(100 * (len(last) - len(planted)) / len(last), 1) if last else None,
        "outcomes": dict(Counter(r.outcome for r in last.values())),
        "rejected": len(rejected),
        "rejected_by_reason": dict(Counter(rejected).most_common()),
    }
