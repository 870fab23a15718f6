"""The setpoint stream off the GIL: the real-time core streams to drives in their own process while the Python
side is stalled, stops the arm by itself, agrees with the Python loop cycle for cycle, and the master copes
with what real drives do."""

from __future__ import annotations

import dataclasses
import logging
import time

import numpy as np
import pytest

from app.bench import catalogue as faults
from app.bench.rig import control_on_sim
from app.control import rtcore
from app.control.loop import ControlError, Mode
from app.control.settings import ControlSettings
from app.control.supervisor import FaultKind
from app.kinematics.model import ArmModel
from app.planning import moves, planner

pytestmark = pytest.mark.usefixtures("core_built")


@pytest.fixture(scope="module")
def settings(cfg) -> ControlSettings:
    return ControlSettings.from_config(cfg)


@pytest.fixture(scope="module")
def standard(cfg):
    model = ArmModel.from_config(cfg)
    w = moves.standard_move(cfg, model)
    return w, planner.plan(model, w, "pso").trajectory


def _hog(seconds: float) -> int:
    """The Python side stalled: a pure-Python loop that never calls into the core (nor releases the GIL to any
    other work) for `seconds`."""
    end, n = time.monotonic() + seconds, 0
    while time.monotonic() < end:
        n += 1
    return n


def test_the_stream_keeps_its_period_while_python_is_stalled(remote):
    s, drives, loop, clock = remote
    q0 = loop.status.q_command
    move = faults.cruise_move(q0, 0.1 * s.limits.velocity, 0.5 * s.limits.acceleration, 2.0)
    loop.play(move)
    wall0 = time.time()
    _hog(1.0)
    wall1 = time.time()
    stamps, missed_setpoints = drives.syncs()
    during = stamps[(stamps >= wall0) & (stamps <= wall1)]
    intervals = np.diff(during)
    # Every period a SYNC, each with fresh setpoints before it, while Python did nothing for the core.
    assert during.size >= 0.8 * (wall1 - wall0) / s.period, during.size
    assert missed_setpoints == 0
    # Never early: a late period is not made up with a short interval.
    assert intervals.min() >= 0.95 * s.period, intervals.min()
    st = loop.wait_for(lambda st: st.mode is not Mode.MOVING, move.duration + 2.0)
    assert st.fault is None and st.mode is Mode.HOLDING


def test_a_stalled_python_side_still_gets_a_controlled_stop(remote):
    s, drives, loop, clock = remote
    q0 = loop.status.q_command
    move = faults.cruise_move(q0, 0.15 * s.limits.velocity, 0.8 * s.limits.acceleration, 2.0)
    since = clock.now_ns()
    loop.play(move)
    time.sleep(0.6)  # at cruise speed
    drives.inject("stop_heartbeat", 1)
    t0 = clock.now_ns()
    _hog(1.0)  # nothing on the Python side runs while the core detects, ramps and holds
    st = loop.status
    assert st.fault is not None and st.fault.kind is FaultKind.HEARTBEAT, st.fault
    assert t0 < st.fault.time_ns < t0 + 0.5e9
    assert st.mode is Mode.FAULTED  # the ramp played out and the drives hold
    out = faults.analyse(s, drives.records(since), st.fault.time_ns)
    assert out["at_rest"], out
    assert out["periods_to_stop"] is not None and out["periods_to_stop"] <= 2, out
    assert out["max_step_ratio"] <= 1 + 1e-3 and out["max_accel_ratio"] <= 1 + 1e-3, out
    with pytest.raises(ControlError, match="faulted"):
        loop.play(move)


def test_the_core_and_the_python_loop_send_the_same_setpoints(settings, cfg, standard):
    """Lockstep, one move and a stop ramp mid-way: the drives receive the same targets from either stream."""
    w, traj = standard
    demands = {}
    for kind in ("c", "python"):
        rig = control_on_sim(dataclasses.replace(settings, rt_core=kind), w[0], lockstep=True)
        try:
            assert rig.loop.rt_core == kind
            rig.loop.enable()
            rig.wait_for(lambda st: st.mode is Mode.HOLDING, 1.0)
            since = rig.clock.now_ns()
            rig.loop.play(traj)
            rig.advance(traj.duration / 2)
            rig.loop.request_stop("test: mid-way")
            rig.wait_for(lambda st: st.mode is Mode.FAULTED, 2.0)
            rig.advance(0.1)
            demands[kind] = np.array([d.log.since(since)[2] for d in rig.sim.drives])
        finally:
            rig.close()
    assert demands["c"].shape == demands["python"].shape
    assert np.abs(demands["c"] - demands["python"]).max() <= 1  # counts


@pytest.mark.parametrize("kind", ["c", "python"])
def test_a_warning_emcy_is_logged_and_an_error_stops(settings, cfg, kind, caplog):
    s = dataclasses.replace(settings, rt_core=kind, bus=dataclasses.replace(settings.bus, emcy_warnings=(0x4210,)))
    rig = control_on_sim(s, cfg.arm.home, lockstep=True)
    try:
        rig.loop.enable()
        rig.wait_for(lambda st: st.mode is Mode.HOLDING, 1.0)
        with caplog.at_level(logging.WARNING):
            rig.sim.emcy(1, 0x4210, register=0)  # a temperature warning, error register clear
            rig.advance(0.1)
        st = rig.loop.status
        assert st.fault is None and st.mode is Mode.HOLDING
        assert "0x4210" in caplog.text and "warning" in caplog.text
        rig.sim.emcy(1, 0x4210, register=0x08)  # the same code with the temperature bit: an error
        st = rig.wait_for(lambda st: st.fault is not None, 0.1)
        assert st.fault.kind is FaultKind.EMCY and "0x4210" in st.fault.message
    finally:
        rig.close()


@pytest.mark.parametrize("kind", ["c", "python"])
def test_a_reset_starts_a_drive_that_fell_back_to_pre_operational(settings, cfg, kind):
    rig = control_on_sim(dataclasses.replace(settings, rt_core=kind), cfg.arm.home, lockstep=True)
    try:
        rig.loop.enable()
        rig.wait_for(lambda st: st.mode is Mode.HOLDING, 1.0)
        rig.sim.nmt(2, 0x80)  # J3's drive drops to pre-operational (a glitch, a communication reset)
        st = rig.wait_for(lambda st: st.fault is not None, 0.2)
        # Whichever tells first: its heartbeat (pre-operational), its silence, or its EMCY on losing SYNC.
        assert st.fault.kind in (FaultKind.HEARTBEAT, FaultKind.FEEDBACK_LOST, FaultKind.EMCY), st.fault
        rig.advance(0.1)
        rig.loop.reset()  # NMT start to every node, then enable
        st = rig.wait_for(lambda st: st.mode is Mode.HOLDING and st.fault is None, 1.0)
        assert rig.sim.drives[2].nmt == "OPERATIONAL"
    finally:
        rig.close()


def test_without_the_core_the_python_loop_runs_and_says_so(settings, cfg, monkeypatch, caplog):
    monkeypatch.setattr(rtcore, "_loaded", True)
    monkeypatch.setattr(rtcore, "_why", "_rtcore.so is not built (python -m app.build)")
    with caplog.at_level(logging.WARNING):
        rig = control_on_sim(settings, cfg.arm.home, lockstep=True)
    try:
        assert rig.loop.rt_core == "python"
        assert "Python thread" in caplog.text and "not built" in caplog.text
    finally:
        rig.close()
    with pytest.raises(ControlError, match="rt_core"):
        control_on_sim(dataclasses.replace(settings, rt_core="c"), cfg.arm.home, lockstep=True)


class _From:
    """A trajectory from t0 of another: what plays after a second play() that continues the first exactly."""

    def __init__(self, traj, t0: float) -> None:
        self.traj, self.t0, self.duration = traj, t0, traj.duration - t0

    def sample(self, t: float):
        return self.traj.sample(t + self.t0)

    def sample_many(self, t):
        return self.traj.sample_many(np.asarray(t) + self.t0)


def test_a_second_play_takes_over_at_the_next_cycle_on_both_streams_alike(settings, cfg):
    """Two plays before a cycle: the later wins. A play while one runs: it takes over at the next cycle. The drives
    receive the same targets from either stream, and no fault."""
    demands = {}
    for kind in ("c", "python"):
        rig = control_on_sim(dataclasses.replace(settings, rt_core=kind), cfg.arm.home, lockstep=True)
        try:
            rig.loop.enable()
            rig.wait_for(lambda st: st.mode is Mode.HOLDING, 1.0)
            q0 = rig.loop.status.q_command
            since = rig.clock.now_ns()
            slow = faults.cruise_move(q0, 0.05 * settings.limits.velocity, 0.5 * settings.limits.acceleration, 1.0)
            fast = faults.cruise_move(q0, -0.1 * settings.limits.velocity, 0.5 * settings.limits.acceleration, 1.0)
            rig.loop.play(slow)
            rig.loop.play(fast)  # handed in before any cycle took the first: this one plays
            rig.step(50)
            rig.loop.play(_From(fast, 50 * settings.period))  # while it runs: the same motion, taken over
            st = rig.wait_for(lambda st: st.mode is Mode.HOLDING, fast.duration + 1.0)
            assert st.fault is None
            demands[kind] = np.array([d.log.since(since)[2] for d in rig.sim.drives])
        finally:
            rig.close()
    assert demands["c"].shape == demands["python"].shape
    assert np.abs(demands["c"] - demands["python"]).max() <= 1  # counts
    j1 = demands["c"][0]
    assert j1[-1] < j1[0]  # the later play's motion (joints backwards), not the first's


def test_every_fault_kind_stops_alike_on_both_streams(settings, cfg):
    """The twin's fault catalogue run through both streams: the same cause, the same number of periods to stop,
    the same ramp within the limits, the same valves."""
    out = {}
    for kind in ("c", "python"):
        rig = control_on_sim(dataclasses.replace(settings, rt_core=kind), cfg.arm.home, lockstep=True)
        try:
            rig.loop.enable()
            rig.wait_for(lambda st: st.mode is Mode.HOLDING, 1.0)
            out[kind] = {k: faults.run_kind(rig, k, sign=1.0 if i % 2 == 0 else -1.0)
                         for i, k in enumerate(faults.KINDS)}
        finally:
            rig.close()
    for k in faults.KINDS:
        c, py = out["c"][k], out["python"][k]
        assert c["stopped"] and py["stopped"], (k, c, py)
        assert c["cause"].split(":")[0] == py["cause"].split(":")[0], (k, c["cause"], py["cause"])
        assert c["valves_safe"] and py["valves_safe"] and c["reset_ok"] and py["reset_ok"], k
        # The stall is injected where each stream has it (the core's own hook; the Python loop's bus): a period
        # apart at most. Every other kind stops on the same period with the same ramp.
        apart = 1 if k == "missed_deadlines" else 0
        assert abs(c["periods_to_stop"] - py["periods_to_stop"]) <= apart, (k, c, py)
        assert max(c["max_step_ratio"], py["max_step_ratio"]) <= 1 + 1e-3
        assert max(c["max_accel_ratio"], py["max_accel_ratio"]) <= 1 + 1e-3
        if not apart:
            assert c["max_step_ratio"] == pytest.approx(py["max_step_ratio"], abs=1e-3), k
