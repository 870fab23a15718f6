"""The twin's fault catalogue: every fault kind injected during a motion of the real control loop on the
simulated drives, and how the arm stopped (`python -m app bench faults` prints it; the tests sweep it).

For each kind the arm holds, the valves are set as mid-cycle (gripper closed on a cutting, cylinder
extended, belt running), a cruise move starts (all joints at 30 % of their speed limits) and the fault is
injected 0.4 s in, at constant speed. What happened is read from the simulated drives' own record of every
step of their position loops (the ground truth, not what the loop believes):

- stopped: the loop latched a fault with this kind's cause, every drive's demand is at rest 0.6 s later, and
  a move asked for while latched is refused and nothing moves.
- periods_to_stop: periods from the loop's detection to the first drive step at which every moving joint
  decelerates or its drive stops itself (1 = the very next SYNC). Target ≤ 2.
- max_setpoint_step_rad: the largest step of any drive's demand position after detection;
  max_step_ratio: the same over v_max·dt of its joint (≤ 1: within the limits); max_accel_ratio: the
  largest change of step over a_max·dt².
- valves_safe: the I/O node's outputs after the stop: gripper still closed, cylinder retracted, belt stopped.
- cause: the latched fault as the log has it; reset_ok: after the injection is undone, reset() brings every
  drive back to Operation Enabled and the arm holds.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from app.bench.rig import SimRig
from app.control.cia402 import State
from app.control.loop import ControlError, Mode
from app.control.settings import ControlSettings
from app.control.supervisor import FaultKind
from app.control.valves import ValveOutputs
from app.planning.trajectory import JointTrajectory, PolySegment

INJECT_AT = 0.4  # s into the move: at cruise speed
SPEED_FRACTION, ACCEL_FRACTION = 0.3, 0.8
CRUISE = 0.75  # s
JUMP = 0.05  # rad: the invalid setpoint, far beyond any joint's v_max·dt

# kind → (causes that count as detecting it, the injection); the invalid setpoint is in the move itself.
KINDS: dict[str, tuple[frozenset[FaultKind], Callable[[SimRig], None] | None]] = {
    "emcy": (frozenset({FaultKind.EMCY}), lambda r: r.sim.emcy(1)),
    "drive_fault": (frozenset({FaultKind.DRIVE_FAULT, FaultKind.EMCY}), lambda r: r.sim.drive_fault(2)),
    "heartbeat_lost": (frozenset({FaultKind.HEARTBEAT}), lambda r: r.sim.stop_heartbeat(1)),
    "lost_frames": (frozenset({FaultKind.FEEDBACK_LOST, FaultKind.HEARTBEAT}), lambda r: r.sim.lose_link(2)),
    "following_error": (frozenset({FaultKind.FOLLOWING_ERROR}), lambda r: r.sim.block(3)),
    "missed_deadlines": (frozenset({FaultKind.MISSED_DEADLINES}), lambda r: r.stall_master(0.0025)),
    "bus_off": (frozenset({FaultKind.BUS_OFF}), lambda r: r.sim.bus_off()),
    "invalid_setpoint": (frozenset({FaultKind.INVALID_SETPOINT}), None),
    "estop": (frozenset({FaultKind.ESTOP}), lambda r: r.sim.press_estop()),
    "stop_request": (frozenset({FaultKind.STOP_REQUEST}), lambda r: r.loop.request_stop("bench: operator stop")),
}


def _poly(c0: np.ndarray, c1: np.ndarray, c2: np.ndarray, duration: float) -> PolySegment:
    return PolySegment(np.column_stack([c0, c1, c2]), duration)


def cruise_move(q0: np.ndarray, velocity: np.ndarray, acceleration: np.ndarray, cruise: float,
                jump_at: float | None = None, jump: np.ndarray | None = None) -> JointTrajectory:
    """A synchronised trapezoid from rest at q0: accelerate, cruise at `velocity` for `cruise` s, decelerate.

    velocity / acceleration must be the same for every joint (one ramp time). With jump_at, the path
    is offset by `jump` from that time on: a setpoint no arm could follow.
    """
    ramp = float(np.max(np.abs(velocity) / acceleration))
    a = velocity / ramp
    zero = np.zeros(6)
    q1 = q0 + 0.5 * a * ramp**2
    pieces = [_poly(q0, zero, 0.5 * a, ramp)]
    if jump_at is None:
        pieces.append(_poly(q1, velocity, zero, cruise))
        q2 = q1 + velocity * cruise
    else:
        first = jump_at - ramp
        pieces.append(_poly(q1, velocity, zero, first))
        pieces.append(_poly(q1 + velocity * first + jump, velocity, zero, cruise - first))
        q2 = q1 + velocity * cruise + jump
    pieces.append(_poly(q2, velocity, -0.5 * a, ramp))
    return JointTrajectory(tuple(pieces))


def _demands(settings: ControlSettings, records: list[tuple]) -> tuple[list[np.ndarray], list[np.ndarray], list[list]]:
    """Per drive: step times (ns), demand (rad), states; from the drives' own records (DriveRecord.since)."""
    scale = settings.bus.scale
    t, d, states = [], [], []
    for j, (tj, sj, dj, _) in enumerate(records):
        t.append(tj)
        d.append((dj - scale.offset_counts[j]) / scale.counts_per_rad[j])
        states.append(sj)
    return t, d, states


def analyse(settings: ControlSettings, records: list[tuple], detect_ns: int) -> dict:
    """periods_to_stop, max_setpoint_step_rad, max_step_ratio, max_accel_ratio, at_rest from the drives' records
    since before the move (one DriveRecord.since per drive)."""
    s = settings
    dt = s.period
    t, d, states = _demands(settings, records)
    periods, step_max, step_ratio, accel_ratio, rest = [], 0.0, 0.0, 0.0, True
    for j in range(6):
        steps = np.diff(d[j])
        first = int(np.searchsorted(t[j], detect_ns, side="right"))  # first sample after detection
        if first < 2 or first >= len(t[j]):
            return {"periods_to_stop": None, "max_setpoint_step_rad": None, "max_step_ratio": None,
                    "max_accel_ratio": None, "at_rest": False}
        before = abs(steps[first - 2])  # the step into the last sample before detection
        after = np.abs(steps[first - 1:])  # steps into the samples after it
        if before > 1e-3 * s.limits.velocity[j] * dt:
            slowing = [k for k, a in enumerate(after)
                       if a < before * (1 - 1e-3) or states[j][first + k] is not State.OPERATION_ENABLED]
            periods.append(slowing[0] + 1 if slowing else None)
        step_max = max(step_max, float(after.max()))
        step_ratio = max(step_ratio, float(after.max() / (s.limits.velocity[j] * dt)))
        change = np.abs(np.diff(steps[first - 2:]))
        accel_ratio = max(accel_ratio, float(change.max() / (s.limits.acceleration[j] * dt**2)))
        rest = rest and bool(np.all(np.abs(steps[-10:]) < 1e-7))
    return {"periods_to_stop": None if None in periods or not periods else max(periods),
            "max_setpoint_step_rad": step_max, "max_step_ratio": step_ratio, "max_accel_ratio": accel_ratio,
            "at_rest": rest}


def run_kind(rig: SimRig, kind: str, sign: float = 1.0) -> dict:
    """Inject `kind` during a cruise move from where the arm holds; measure; undo it and reset."""
    causes, inject = KINDS[kind]
    loop, sim, s = rig.loop, rig.sim, rig.settings
    io = s.valves.io
    mid_cycle = ValveOutputs(gripper_closed=True, cylinder_extended=True, belt_running=True)
    want = (1 << io.gripper) | (1 << io.cylinder) | (1 << io.belt)
    loop.set_valves(mid_cycle)
    rig.wait_for(lambda st: sim.io.outputs == want, 0.5)
    held = rig.wait_for(lambda st: st.mode is Mode.HOLDING, 2.0)
    v = sign * SPEED_FRACTION * s.limits.velocity
    jump = np.zeros(6)
    jump[0] = JUMP
    move = cruise_move(held.q_command, v, ACCEL_FRACTION * s.limits.acceleration, CRUISE,
                       jump_at=INJECT_AT if kind == "invalid_setpoint" else None, jump=jump)
    since = rig.clock.now_ns()
    loop.play(move)
    rig.advance(INJECT_AT)
    if inject is not None:
        inject(rig)
    try:
        st = rig.wait_for(lambda st: st.fault is not None, 1.0)
    except TimeoutError:
        st = loop.status
    fault = st.fault
    rig.advance(0.6)
    try:
        loop.play(move)
        refused = False
    except ControlError:
        refused = True
    before = [d.demand for d in sim.drives]
    rig.advance(0.1)
    still = all(abs(d.demand - b) < 1.0 for d, b in zip(sim.drives, before, strict=True))
    records = [drive.log.since(since) for drive in sim.drives]
    out = analyse(s, records, fault.time_ns if fault is not None else rig.clock.now_ns())
    outputs = sim.io.outputs
    valves_safe = bool(outputs >> io.gripper & 1) and not outputs >> io.cylinder & 1 and not outputs >> io.belt & 1
    rig.heal()
    rig.advance(0.1)
    loop.reset()
    try:
        rig.wait_for(lambda st: st.mode is Mode.HOLDING and st.fault is None, 2.0)
        reset_ok = True
    except TimeoutError:
        reset_ok = False
    detected = fault is not None and fault.kind in causes
    return {
        "stopped": bool(detected and out.pop("at_rest") and refused and still),
        **{k: v for k, v in out.items() if k != "at_rest"},
        "valves_safe": valves_safe,
        "cause": str(fault) if fault is not None else None,
        "reset_ok": reset_ok,
    }


def within_targets(r: dict) -> bool:
    return bool(r["stopped"] and r["periods_to_stop"] is not None and r["periods_to_stop"] <= 2
                and r["max_step_ratio"] <= 1.0 + 1e-3 and r["valves_safe"] and r["reset_ok"])
