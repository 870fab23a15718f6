"""The CiA 402 master and the control loop against the simulated drives on python-can's virtual bus: boot,
enable, a motion, every fault kind and the reset after it.

Most tests run in lockstep (a ManualClock, one control cycle and the drives' answer per step): deterministic,
faster than real time, and blind to how busy this machine is. Two run the threads in real time.
"""

import dataclasses
import os

import can
import canopen
import numpy as np
import pytest

from app.bench import catalogue as faults
from app.bench.rig import control_on_sim
from app.control import cia402
from app.control.cia402 import State
from app.control.clock import MonotonicClock
from app.control.loop import ControlError, ControlLoop, Mode
from app.control.master import BootError, Master, open_bus
from app.control.settings import ControlSettings
from app.control.supervisor import FaultKind
from app.control.valves import CanIoValves, ValveOutputs
from app.kinematics.model import ArmModel
from app.planning import moves, planner
from app.sim.drives import SimulatedDrives, drive_od
from app.sim.plant import THREADED_FOLLOWING_ERROR


@pytest.fixture(scope="module")
def settings(cfg) -> ControlSettings:
    return ControlSettings.from_config(cfg)


@pytest.fixture(params=["c", "python"])
def rig(request, settings, cfg):
    """The lockstep rig on each stream: the real-time core and the Python loop must agree on every check."""
    r = control_on_sim(dataclasses.replace(settings, rt_core=request.param), cfg.arm.home, lockstep=True)
    assert r.loop.rt_core == request.param
    r.loop.enable()
    r.wait_for(lambda st: st.mode is Mode.HOLDING, 1.0)
    yield r
    r.close()


@pytest.fixture(scope="module")
def standard(cfg):
    model = ArmModel.from_config(cfg)
    w = moves.standard_move(cfg, model)
    return w, planner.plan(model, w, "pso").trajectory


def test_boot_configures_every_drive_for_csp_and_the_io_node(rig, settings):
    s = settings.bus
    for j, d in enumerate(rig.sim.drives):
        assert d.value(cia402.MODES_OF_OPERATION) == cia402.MODE_CSP
        assert d.value(0x1600, 0) == 2 and [d.value(0x1600, i) for i in (1, 2)] == [0x60400010, 0x607A0020]
        assert d.value(0x1A00, 0) == 2 and [d.value(0x1A00, i) for i in (1, 2)] == [0x60410010, 0x60640020]
        assert d.value(0x1400, 2) == d.value(0x1800, 2) == 1  # both on SYNC
        others = [c + k for c in (0x1400, 0x1800) for k in (1, 2, 3) if c + k in d.node.object_dictionary]
        assert len(others) == (2 if j == 5 else 6)  # the wrist's drive has two PDOs a direction
        assert all(d.value(c, 1) & 0x8000_0000 for c in others)  # the other PDOs off
        # Every TPDO keeps bit 30 (no RTR): the drive refuses a COB-ID without it.
        assert all(d.value(0x1800 + k, 1) & 0x4000_0000 for k in range(4) if 0x1800 + k in d.node.object_dictionary)
        assert d.value(0x1017) == 20 and d.value(0x1016, 1) == (s.master_node << 16) | 50
        assert d.value(cia402.ABORT_CONNECTION) == cia402.ABORT_QUICK_STOP
        assert d.value(cia402.QUICK_STOP_OPTION) == cia402.QUICK_STOP_HOLD
        assert d.value(0x1006) == 4000
        lo, hi = s.scale.to_counts(settings.limits.lower)[j], s.scale.to_counts(settings.limits.upper)[j]
        assert (d.value(cia402.SOFTWARE_LIMITS, 1), d.value(cia402.SOFTWARE_LIMITS, 2)) == (lo, hi)
        assert d.nmt == "OPERATIONAL" and d.state is State.OPERATION_ENABLED
    io, bits = rig.sim.io, settings.valves.io
    assert io.value(0x6206, 1) == (1 << bits.cylinder) | (1 << bits.belt)  # the gripper bit keeps its state
    assert io.nmt == "OPERATIONAL"


def test_boot_names_a_node_that_does_not_answer(settings, cfg):
    sim = SimulatedDrives(settings, cfg.arm.home, clock=MonotonicClock())
    sim.start()
    try:
        missing = dataclasses.replace(settings.bus, nodes=(1, 2, 3, 4, 5, 9), boot_timeout=0.3)
        master = Master(sim.master_bus, dataclasses.replace(settings, bus=missing), MonotonicClock())
        with pytest.raises(BootError, match=r"node\(s\) \[9\]"):
            master.boot()
    finally:
        sim.close()


def test_boot_checks_each_drive_against_its_eds(settings, cfg, tmp_path):
    paths = []
    for node in settings.bus.nodes:
        od = drive_od(node)
        if node == 4:
            del od[cia402.TARGET_POSITION]
        paths.append(str(tmp_path / f"drive{node}.eds"))
        canopen.export_od(od, paths[-1])
    with_eds = dataclasses.replace(settings, bus=dataclasses.replace(settings.bus, eds=tuple(paths)))
    with pytest.raises(BootError, match=r"node 4: EDS .*drive4.eds: 0x607A:0 missing"):
        control_on_sim(with_eds, cfg.arm.home, lockstep=True)
    canopen.export_od(drive_od(4), paths[3])
    control_on_sim(with_eds, cfg.arm.home, lockstep=True).close()


def test_nothing_moves_before_enable(settings, cfg, standard):
    r = control_on_sim(settings, cfg.arm.home, lockstep=True)
    try:
        r.step(10)
        assert r.loop.status.mode is Mode.DISABLED
        assert all(d.state is State.SWITCH_ON_DISABLED for d in r.sim.drives)
        with pytest.raises(ControlError, match="disabled"):
            r.loop.play(standard[1])
    finally:
        r.close()


def test_a_planned_move_arrives_within_the_limits(settings, cfg, standard):
    w, traj = standard
    r = control_on_sim(settings, w[0], lockstep=True)
    try:
        r.loop.enable()
        r.wait_for(lambda st: st.mode is Mode.HOLDING, 1.0)
        since = r.clock.now_ns()
        r.loop.play(traj)
        r.wait_for(lambda st: st.mode is Mode.MOVING, 0.1)
        st = r.wait_for(lambda st: st.mode is not Mode.MOVING, traj.duration + 0.5)
        assert st.mode is Mode.HOLDING and st.fault is None
        r.advance(0.05)
        assert np.allclose(r.loop.status.q_actual, w[-1], atol=1e-5)
        for j, d in enumerate(r.sim.drives):
            _, _, demand, _ = d.log.since(since)
            steps = np.abs(np.diff(demand)) / settings.bus.scale.counts_per_rad[j]
            assert steps.max() <= settings.limits.velocity[j] * settings.period * (1 + 1e-3)
        assert r.loop.timing.missed == 0
    finally:
        r.close()


@pytest.mark.parametrize("kind", list(faults.KINDS))
def test_each_fault_stops_the_arm_makes_valves_safe_and_needs_a_reset(rig, kind):
    result = faults.run_kind(rig, kind)
    assert result["stopped"], result
    assert result["periods_to_stop"] <= 2, result
    assert result["max_step_ratio"] <= 1 + 1e-3, result
    assert result["max_accel_ratio"] <= 1 + 1e-3, result
    assert result["valves_safe"], result
    assert result["reset_ok"], result
    expected, _ = faults.KINDS[kind]
    assert any(result["cause"].startswith(k.value) for k in expected), result


def test_a_silent_drive_fault_is_seen_in_its_statusword(rig):
    rig.sim.drive_fault(4, emcy=False)
    st = rig.wait_for(lambda st: st.fault is not None, 0.1)
    assert st.fault.kind is FaultKind.DRIVE_FAULT and "joint 5" in st.fault.message


def test_a_reset_while_the_estop_is_pressed_moves_nothing(rig, standard):
    rig.sim.press_estop()
    rig.wait_for(lambda st: st.fault is not None, 0.1)
    rig.advance(0.3)
    before = [d.demand for d in rig.sim.drives]
    rig.loop.reset()
    rig.advance(0.3)
    st = rig.loop.status
    assert st.mode is Mode.FAULTED and st.fault.kind is FaultKind.ESTOP
    assert [d.demand for d in rig.sim.drives] == before
    with pytest.raises(ControlError, match="faulted"):
        rig.loop.play(standard[1])


def test_valve_commands_wait_for_the_reset(rig, settings):
    rig.loop.request_stop("test")
    rig.wait_for(lambda st: st.mode is Mode.FAULTED, 1.0)
    rig.loop.set_valves(ValveOutputs(cylinder_extended=True))
    rig.advance(0.2)
    assert not rig.sim.io.outputs >> settings.valves.io.cylinder & 1
    rig.loop.reset()
    rig.wait_for(lambda st: st.mode is Mode.HOLDING, 1.0)
    rig.loop.set_valves(ValveOutputs(cylinder_extended=True))
    rig.advance(0.05)
    assert rig.sim.io.outputs >> settings.valves.io.cylinder & 1


def test_drives_and_io_node_stop_by_themselves_when_the_master_dies(rig, settings):
    rig.loop.set_valves(ValveOutputs(gripper_closed=True, cylinder_extended=True, belt_running=True))
    rig.advance(0.05)
    for _ in range(round(0.2 / settings.period)):  # the control loop is gone: only the drives go on
        rig.sim.step()
        rig.clock.advance(rig.loop.period_ns)
    assert all(d.state is State.QUICK_STOP_ACTIVE for d in rig.sim.drives)
    io = settings.valves.io
    assert rig.sim.io.outputs == 1 << io.gripper


def test_the_io_node_lost_is_a_fault(rig):
    rig.sim.lose_io_link()
    st = rig.wait_for(lambda st: st.fault is not None, 0.2)
    assert st.fault.kind in (FaultKind.FEEDBACK_LOST, FaultKind.HEARTBEAT) and "7" in st.fault.message


def _tolerant(settings: ControlSettings, **bus) -> ControlSettings:
    """Real-time runs on a shared machine: deadlines, heartbeats and feedback that a busy neighbour cannot trip,
    and SCHED_FIFO for the loop and the drives where the OS allows it (elsewhere a warning, normal priority)."""
    return dataclasses.replace(settings, max_missed_deadlines=10**6, feedback_timeout=250, realtime_priority=50,
                               bus=dataclasses.replace(settings.bus, heartbeat_timeout=1.0, **bus))


@pytest.mark.parametrize(("rt_core", "sync_source"), [("c", "auto"), ("python", "loop"), ("python", "periodic")])
def test_real_time_threads_stream_a_move_and_disable(settings, cfg, standard, rt_core, sync_source):
    w, traj = standard
    tolerant = dataclasses.replace(_tolerant(settings, sync_source=sync_source), rt_core=rt_core)
    if rt_core == "python":  # the fallback shares the GIL: under load its feedback is stale by tens of ms
        tolerant = dataclasses.replace(tolerant, following_error=THREADED_FOLLOWING_ERROR)
    r = control_on_sim(tolerant, w[0], sync_watchdog=250)
    try:
        assert r.loop.rt_core == rt_core
        assert r.loop.periodic_sync is (sync_source == "periodic")
        r.loop.enable()
        r.loop.wait_for(lambda st: st.mode is Mode.HOLDING, 2.0)
        c0, syncs0 = r.loop.timing.count, r.sim.drives[0].sync_count
        r.loop.play(traj)
        r.loop.wait_for(lambda st: st.mode is Mode.MOVING, 1.0)
        st = r.loop.wait_for(lambda st: st.mode is not Mode.MOVING, traj.duration + 2.0)
        assert st.fault is None and st.mode is Mode.HOLDING
        cycles = r.loop.timing.count - c0
        assert cycles >= traj.duration / settings.period
        assert r.sim.drives[0].sync_count - syncs0 >= 0.9 * cycles
        r.loop.wait_for(lambda st: np.allclose(st.q_actual, w[-1], atol=1e-4), 1.0)
    finally:
        r.close()
    assert r.loop.status.mode is Mode.DISABLED
    assert all(d.state is State.SWITCH_ON_DISABLED for d in r.sim.drives)


def test_the_master_boots_over_a_bus_opened_from_the_configuration(settings, cfg):
    """python-can's bus the configuration names (its virtual one here), bridged to the simulated drives' wire."""
    sim = SimulatedDrives(settings, cfg.arm.home, clock=MonotonicClock())
    sim.start()
    bus = open_bus(dataclasses.replace(settings.bus, interface="virtual", channel="boot-from-config"))
    side = can.Bus(interface="virtual", channel="boot-from-config")
    bridges = [can.Notifier(side, [can.RedirectReader(sim.master_bus)], 0.01),
               can.Notifier(sim.master_bus, [can.RedirectReader(side)], 0.01)]
    try:
        master = Master(bus, settings, MonotonicClock())
        master.boot()
        assert master.nmt_state == dict.fromkeys((1, 2, 3, 4, 5, 6, 7), 5)
        assert all(d.nmt == "OPERATIONAL" for d in sim.drives)
    finally:
        for b in bridges:
            b.stop(1.0)
        side.shutdown()
        bus.shutdown()
        sim.close()


@pytest.mark.skipif(not os.path.exists("/sys/class/net/vcan0"), reason="no vcan0 (ip link add dev vcan0 type vcan)")
def test_the_same_master_streams_over_socketcan_vcan0(settings, cfg, standard):
    """SocketCAN as on the Jetson (SYNC from the kernel's broadcast manager): vcan0 bridged to the simulated
    drives' wire."""
    w, traj = standard
    tolerant = _tolerant(settings, interface="socketcan", channel="vcan0", sync_source="auto")
    sim = SimulatedDrives(tolerant, w[0], clock=MonotonicClock(), sync_watchdog=250)
    sim.start()
    vcan, wire = open_bus(tolerant.bus), sim.master_bus
    side = can.Bus(interface="socketcan", channel="vcan0")
    bridges = [can.Notifier(side, [can.RedirectReader(wire)], 0.01), can.Notifier(wire, [can.RedirectReader(side)],
                                                                                 0.01)]
    try:
        clock = MonotonicClock()
        master = Master(vcan, tolerant, clock)
        master.boot()
        loop = ControlLoop(tolerant, master, CanIoValves(master, tolerant.valves.io, 100_000_000), clock)
        assert loop.periodic_sync
        loop.start()
        loop.enable()
        loop.wait_for(lambda st: st.mode is Mode.HOLDING, 2.0)
        loop.play(traj)
        loop.wait_for(lambda st: st.mode is Mode.MOVING, 1.0)
        st = loop.wait_for(lambda st: st.mode is not Mode.MOVING, traj.duration + 2.0)
        assert st.fault is None
        loop.wait_for(lambda st: np.allclose(st.q_actual, w[-1], atol=1e-4), 1.0)
        loop.close()
    finally:
        for b in bridges:
            b.stop(1.0)
        for bus in (vcan, wire, side):
            bus.shutdown()
        sim.close()
