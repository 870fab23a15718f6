"""The setpoint stream as a safety component, on both streams (the real-time core and the Python loop): a fault
while closing still ends with every drive disabled, the host watchdog stops the arm when the cell stops
calling in, SYNC leads each cycle's setpoints, a full transmit queue is not a bus-off, a drive slow to come back
after a reset is given its grace, and the core refuses what it cannot run.

Lockstep (a ManualClock, one control cycle and the drives' answer per step) wherever the behaviour allows: the
outcome is the same on a loaded machine. The host watchdog is also run in real time, where it matters: the
Python side stalled under the core, and a cell thread that never returns."""

from __future__ import annotations

import ctypes
import dataclasses
import errno
import logging
import socket
import threading
import time

import can
import numpy as np
import pytest

from app import config
from app.bench import catalogue as faults
from app.bench.rig import control_on_sim
from app.cell.assembly import Cell
from app.cell.schedule import RealTime
from app.config import tomllib
from app.control import rtcore
from app.control.cia402 import ENERGISED, State
from app.control.clock import ManualClock, Ticker
from app.control.loop import ControlError, Mode
from app.control.settings import ControlSettings
from app.control.supervisor import FaultKind
from app.control.valves import ValveOutputs
from app.sim.cell import shipped_calibration, twin_parts
from app.sim.plant import SimConfig, TwinPlant

STREAMS = ["c", "python"]
MID_CYCLE = ValveOutputs(gripper_closed=True, cylinder_extended=True, belt_running=True)


@pytest.fixture(scope="module")
def settings(cfg) -> ControlSettings:
    return ControlSettings.from_config(cfg)


def _rig(settings, cfg, kind: str, **changes):
    rig = control_on_sim(dataclasses.replace(settings, rt_core=kind, **changes), cfg.arm.home, lockstep=True)
    assert rig.loop.rt_core == kind
    rig.loop.enable()
    rig.wait_for(lambda st: st.mode is Mode.HOLDING, 1.0)
    return rig


def _moving(rig, settings, speed: float = 0.3, cruise: float = 1.0) -> None:
    """Valves as mid-cycle, and the arm at cruise speed (`speed` of its joints' limits) for `cruise` s."""
    rig.loop.set_valves(MID_CYCLE)
    rig.advance(0.05)
    q0 = rig.loop.status.q_command
    rig.loop.play(faults.cruise_move(q0, speed * settings.limits.velocity, 0.8 * settings.limits.acceleration,
                                     cruise))
    rig.advance(0.4)
    assert rig.loop.status.mode is Mode.MOVING


def _valves_safe(rig, settings) -> bool:
    io, out = settings.valves.io, rig.sim.io.outputs
    return bool(out >> io.gripper & 1) and not out >> io.cylinder & 1 and not out >> io.belt & 1


def _sniffed(rig) -> list[int]:
    """The identifiers of every frame the drives' side takes off the wire from now on, in order (a bus analyser)."""
    seen: list[int] = []
    take = rig.sim._on_frame

    def sniff(msg, now):
        seen.append(msg.arbitration_id)
        take(msg, now)

    rig.sim._on_frame = sniff
    return seen


def _energised(rig) -> list[int]:
    return [j + 1 for j, d in enumerate(rig.sim.drives) if d.state in ENERGISED]


# ---- a fault while closing -------------------------------------------------------------------------------

INJECT = {
    "heartbeat_lost": (FaultKind.HEARTBEAT, lambda rig: rig.sim.stop_heartbeat(1)),
    "emcy": (FaultKind.EMCY, lambda rig: rig.sim.emcy(1)),
    "bus_off": (FaultKind.BUS_OFF, lambda rig: rig.sim.bus_off()),
}


@pytest.mark.parametrize("kind", STREAMS)
@pytest.mark.parametrize("fault", list(INJECT))
def test_a_fault_while_closing_still_ends_with_every_drive_disabled(settings, cfg, kind, fault):
    rig = _rig(settings, cfg, kind)
    try:
        _moving(rig, settings)
        rig.loop.disable()  # what close() asks first: the arm ramped to rest, then every drive disabled
        rig.step(5)  # into the stop ramp
        assert rig.loop.status.mode is Mode.STOPPING
        cause, inject = INJECT[fault]
        inject(rig)
        if fault == "bus_off":
            rig.advance(0.1)
            assert rig.loop.status.mode is not Mode.DISABLED  # nothing confirmed through a bus that is off
            rig.sim.heal()  # the controller's restart-ms: the bus is back
        st = rig.wait_for(lambda st: st.mode is Mode.DISABLED, 2.0)
        assert st.fault is not None and st.fault.kind is cause, st.fault
        assert _energised(rig) == []  # no drive left in Operation Enabled or Quick Stop Active
        assert rig.loop.undisabled() == ()
        assert _valves_safe(rig, settings)
    finally:
        rig.close()


@pytest.mark.parametrize("kind", STREAMS)
def test_a_drive_counts_as_disabled_only_once_it_reports_so(settings, cfg, kind):
    rig = _rig(settings, cfg, kind)
    try:
        rig.loop.request_stop("test: faulted, the drives holding in Quick Stop Active")
        rig.wait_for(lambda st: st.mode is Mode.FAULTED, 1.0)
        rig.advance(0.05)
        assert all(d.state is State.QUICK_STOP_ACTIVE for d in rig.sim.drives)
        rig.loop.disable()
        rig.step(2)  # Disable Voltage sent; the drives' reports of it are not in yet
        assert rig.loop.status.mode is Mode.DISABLING and rig.loop.undisabled() == (1, 2, 3, 4, 5, 6)
        st = rig.wait_for(lambda st: st.mode is Mode.DISABLED, 0.1)
        assert _energised(rig) == [] and st.fault.kind is FaultKind.STOP_REQUEST
    finally:
        rig.close()


@pytest.mark.parametrize("kind", STREAMS)
def test_a_bus_that_stays_off_leaves_the_close_naming_every_drive_that_did_not_confirm(settings, cfg, kind):
    rig = _rig(settings, cfg, kind)
    try:
        _moving(rig, settings)
        rig.loop.disable()
        rig.step(2)
        rig.sim.bus_off()
        rig.advance(1.0)
        st = rig.loop.status
        assert st.fault is not None and st.fault.kind is FaultKind.BUS_OFF
        assert st.mode is not Mode.DISABLED  # never claimed
        assert rig.loop.undisabled() == (1, 2, 3, 4, 5, 6)
        # Meanwhile the drives stopped themselves on the lost heartbeat (0x6007: quick stop), and hold.
        assert all(d.state is State.QUICK_STOP_ACTIVE for d in rig.sim.drives)
    finally:
        rig.close()


# ---- the host watchdog -------------------------------------------------------------------------------------

@pytest.mark.parametrize("kind", STREAMS)
def test_a_host_that_stops_calling_in_gets_the_controlled_stop_with_the_valves_safe(settings, cfg, kind):
    rig = _rig(settings, cfg, kind)
    try:
        _moving(rig, settings, speed=0.05, cruise=4 * settings.host_timeout)
        for _ in range(round(2 * settings.host_timeout / settings.period)):  # calling in every step: no fault
            rig.loop.host_alive()
            rig.step()
        assert rig.loop.status.fault is None
        since = rig.clock.now_ns()
        st = rig.wait_for(lambda st: st.fault is not None, settings.host_timeout + 0.1)  # silent from here
        assert st.fault.kind is FaultKind.HOST_TIMEOUT and "host" in st.fault.message
        assert settings.host_timeout * 1e9 <= st.fault.time_ns - since <= (settings.host_timeout + 0.01) * 1e9
        assert st.mode is Mode.STOPPING  # our ramp, along the path
        st = rig.wait_for(lambda st: st.mode is Mode.FAULTED, 1.0)
        rig.advance(0.05)
        assert _valves_safe(rig, settings)
        assert all(d.state is State.QUICK_STOP_ACTIVE for d in rig.sim.drives)  # at rest, held
    finally:
        rig.close()


@pytest.mark.parametrize("kind", STREAMS)
def test_a_host_that_never_called_in_is_not_watched(settings, cfg, kind):
    """Armed by the first call: the boot, the enable and a bench that drives the stream alone are not faults."""
    rig = _rig(settings, cfg, kind)
    try:
        rig.advance(2 * settings.host_timeout)
        assert rig.loop.status.fault is None
    finally:
        rig.close()


@pytest.mark.usefixtures("core_built")
def test_the_core_stops_the_arm_when_the_whole_python_side_stalls(remote):
    s, drives, loop, clock = remote
    caller = threading.Event()

    def cell() -> None:  # the cell calling in every period
        while not caller.is_set():
            loop.host_alive()
            time.sleep(s.period)

    t = threading.Thread(target=cell, daemon=True)
    t.start()
    try:
        q0 = loop.status.q_command
        loop.play(faults.cruise_move(q0, 0.1 * s.limits.velocity, 0.5 * s.limits.acceleration, 3.0))
        time.sleep(0.3)
        assert loop.status.fault is None
        t0 = clock.now_ns()
        # A call that holds the GIL (PyDLL does not release it): no Python thread runs, the cell's neither.
        ctypes.PyDLL(None).usleep(ctypes.c_uint(round(3 * s.host_timeout * 1e6)))
        st = loop.status
        assert st.fault is not None and st.fault.kind is FaultKind.HOST_TIMEOUT, st.fault
        # From the cell's last call, a few ms before the stall began, to within the stall.
        assert t0 + (s.host_timeout - 0.05) * 1e9 < st.fault.time_ns < t0 + (s.host_timeout + 0.25) * 1e9
        assert st.mode is Mode.FAULTED  # the ramp played out while Python was stalled
    finally:
        caller.set()
        t.join()


def _twin_cfg(kind: str) -> config.CellConfig:
    table = tomllib.loads(config.DEFAULT_PATH.read_text(encoding="utf-8"))
    table["control"]["rt_core"] = kind
    return config.parse(table)


class NoDetector:
    def detect(self, rgb):
        return []


@pytest.mark.parametrize("kind", STREAMS)
def test_a_cell_thread_that_never_returns_stops_the_arm(kind, tmp_path, request):
    if kind == "c":
        request.getfixturevalue("core_built")
    cfg = _twin_cfg(kind)
    plant = TwinPlant(cfg, SimConfig(unfit=0.0), threaded=True)
    cell = Cell(cfg, twin_parts(plant), NoDetector(), shipped_calibration(), tmp_path)
    sched = RealTime(cell)
    release = threading.Event()
    steps = 0

    def done() -> bool:  # the cell's thread: a few steps, then one that never returns
        nonlocal steps
        steps += 1
        if steps == 50:
            release.wait()
        return False

    t = threading.Thread(target=sched.run_until, args=(done, 60.0), daemon=True)
    try:
        assert cell.loop.rt_core == kind
        t.start()
        host_timeout = cell.control.host_timeout
        st = cell.loop.wait_for(lambda st: st.fault is not None, 50 * cell.period + host_timeout + 5.0)
        assert st.fault.kind is FaultKind.HOST_TIMEOUT, st.fault
        assert steps == 50  # it came while the cell's thread hung, not from anything before
        st = cell.loop.wait_for(lambda st: st.mode is Mode.FAULTED, 2.0)
        assert not st.valves.belt_running and not st.valves.cylinder_extended
    finally:
        release.set()
        t.join(70.0)
        sched.close()


# ---- SYNC first, and no SYNC sooner than a period after the last ------------------------------------------

@pytest.mark.parametrize("kind", STREAMS)
def test_each_cycle_sends_sync_before_the_setpoints_the_drives_latch_at_the_next(settings, cfg, kind):
    rig = _rig(settings, cfg, kind)
    try:
        seen = _sniffed(rig)
        rig.step(20)
        rpdos = {0x200 + n for n in settings.bus.nodes}
        syncs = [i for i, cob in enumerate(seen) if cob == 0x080]
        assert len(syncs) == 20
        for a, b in zip(syncs, syncs[1:], strict=False):  # between two SYNCs: the six RPDOs, each once
            assert sorted(c for c in seen[a + 1:b] if c in rpdos) == sorted(rpdos)
        assert seen[0] == 0x080 and not rpdos & set(seen[:syncs[0]])
    finally:
        rig.close()


def test_a_late_cycle_of_the_python_loop_moves_its_schedule_rather_than_bunching_syncs():
    clock = ManualClock(0)
    period = 4_000_000
    ticker = Ticker(clock, period, period)
    sent = []
    for late in (0, 0, 2_400_000, 0, 0, 1_000_000, 0):
        due, _ = ticker.wait()
        clock.advance(late)  # woken this late (a busy CPU), then SYNC at once
        sent.append(clock.now_ns())
        ticker.started(clock.now_ns())
    gaps = np.diff(sent)
    assert gaps.min() >= 0.95 * period, gaps  # 0.4 periods between two without the fix


# ---- the transmit queue, pass-through frames ---------------------------------------------------------------

def _full_queue(rig, sends: int) -> None:
    """The next `sends` sends find the transmit queue full (ENOBUFS), on either stream."""
    if rig.loop.rt_core == "c":
        rig.loop.inject_busy(sends)
        return
    bus = rig.master.bus
    send = bus.send
    left = [sends]

    def busy(msg, timeout=None):
        if left[0] != 0:
            left[0] -= 1
            raise can.CanOperationError("No buffer space available", errno.ENOBUFS)
        return send(msg, timeout)

    bus.send = busy


@pytest.mark.parametrize("kind", STREAMS)
def test_a_transmit_queue_full_for_a_moment_is_tried_again_not_a_bus_off(settings, cfg, kind):
    # Two refused sends, tried again 50 µs apart until the deadline (here the whole period). On a loaded machine
    # the loop's thread (not SCHED_FIFO here) may be left waiting past the deadline between two tries: then the
    # fault is the right answer, and it must name the deadline. Of three tries, one gets its sends through.
    outcomes = []
    for _ in range(3):
        rig = _rig(settings, cfg, kind, deadline=settings.period)
        try:
            _full_queue(rig, 2)
            rig.advance(0.2)
            st = rig.loop.status
            busy = rig.loop.core.status().tx_busy if kind == "c" else rig.master.tx_busy
        finally:
            rig.close()
        assert busy == 2  # both refusals counted, and tried again
        outcomes.append(st)
        if st.fault is None:
            assert st.mode is Mode.HOLDING
            break
        assert st.fault.kind is FaultKind.BUS_OFF and "not sent within the deadline" in st.fault.message
    assert outcomes[-1].fault is None, [str(o.fault) for o in outcomes]


@pytest.mark.parametrize("kind", STREAMS)
def test_a_transmit_queue_that_stays_full_is_a_fault_naming_the_deadline(settings, cfg, kind):
    rig = _rig(settings, cfg, kind)
    try:
        _full_queue(rig, -1)
        st = rig.wait_for(lambda st: st.fault is not None, 0.1)
        assert st.fault.kind is FaultKind.BUS_OFF and "not sent within the deadline" in st.fault.message
    finally:
        rig.close()


@pytest.mark.usefixtures("core_built")
def test_pass_through_frames_go_after_the_cycles_own_and_a_few_a_cycle(settings, cfg):
    rig = _rig(settings, cfg, "c")
    try:
        cobs = _sniffed(rig)
        for k in range(30):  # SDO requests to a node nobody is: nothing answers, nothing changes
            rig.master.bus.send(can.Message(arbitration_id=0x600 + 100, data=bytes([0x40, k, 0, 0, 0, 0, 0, 0]),
                                            is_extended_id=False))
        rig.step(6)
        starts = [i for i, c in enumerate(cobs) if c == 0x080]
        seen = [cobs[a:b] for a, b in zip(starts, [*starts[1:], len(cobs)], strict=True)]
        per_cycle = [sum(1 for c in cyc if c == 0x664) for cyc in seen]
        assert sum(per_cycle) == 30 and max(per_cycle) <= rtcore.PASS_PER_CYCLE
        for cyc in seen:  # the cycle's own frames first
            cyclic = [i for i, c in enumerate(cyc) if c != 0x664]
            passed = [i for i, c in enumerate(cyc) if c == 0x664]
            assert not passed or max(cyclic) < min(passed)
        assert rig.loop.status.fault is None
    finally:
        rig.close()


# ---- after a reset ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("kind", STREAMS)
def test_a_drive_slow_to_come_back_after_a_reset_does_not_fail_it(settings, cfg, kind):
    rig = _rig(settings, cfg, kind)
    try:
        rig.loop.request_stop("test: a stop, then reset")
        rig.wait_for(lambda st: st.mode is Mode.FAULTED, 1.0)
        rig.loop.reset()
        rig.sim.lose_link(2)  # J3's drive silent for 20 ms while it comes back to operational (grace: 40 ms)
        rig.advance(0.020)
        rig.sim.heal()
        st = rig.wait_for(lambda st: st.mode is Mode.HOLDING, 1.0)
        assert st.fault is None
    finally:
        rig.close()


# ---- what the core takes ------------------------------------------------------------------------------------

core_only = pytest.mark.usefixtures("core_built")


@core_only
@pytest.mark.parametrize(("change", "named"), [
    (lambda s: dataclasses.replace(s, bus=dataclasses.replace(s.bus, period=0.0)), "period"),
    (lambda s: dataclasses.replace(s, bus=dataclasses.replace(s.bus, heartbeat_timeout=0.0)), "heartbeat"),
    (lambda s: dataclasses.replace(s, limits=dataclasses.replace(s.limits, acceleration=np.zeros(6))),
     "acceleration"),
    (lambda s: dataclasses.replace(s, valves=dataclasses.replace(
        s.valves, io=dataclasses.replace(s.valves.io, estop_ok=32))), "e-stop"),
])
def test_the_core_refuses_a_configuration_it_cannot_run_and_says_what(settings, change, named):
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    try:
        with pytest.raises(ControlError, match=named):
            rtcore.Core(change(settings), a.fileno())
    finally:
        a.close()
        b.close()


@core_only
def test_the_core_keeps_its_own_descriptor_when_the_bus_closes_its_own(settings, cfg):
    rig = _rig(settings, cfg, "c")
    try:
        rig.sim.master_bus.sock.close()  # the bus that owned the descriptor let go of it
        rig.advance(0.2)
        st = rig.loop.status
        assert st.fault is None and st.mode is Mode.HOLDING
    finally:
        rig.close()


@pytest.mark.parametrize("kind", STREAMS)
def test_a_datagram_that_is_no_can_frame_is_not_read(settings, cfg, kind):
    rig = _rig(settings, cfg, kind)
    try:
        node = settings.bus.nodes[0]
        # 12 bytes that would read as J1's TPDO with a statusword of Fault (0x0008), were they taken as a frame.
        rig.sim.wire.sock.send((0x180 + node).to_bytes(4, "little") + bytes([6, 0, 0, 0, 0x08, 0, 0, 0]))
        rig.advance(0.05)
        st = rig.loop.status
        assert st.fault is None and st.mode is Mode.HOLDING
    finally:
        rig.close()


@core_only
def test_the_core_locks_its_memory_and_says_so(settings, cfg, caplog):
    with caplog.at_level(logging.INFO):
        rig = control_on_sim(dataclasses.replace(settings, rt_core="c"), cfg.arm.home, lockstep=False)
    try:
        locked = rig.loop.core.status().mem_locked
        assert locked != 0
        assert ("memory is locked" in caplog.text) if locked > 0 else ("mlockall refused" in caplog.text)
    finally:
        rig.close()


@core_only
def test_the_twins_fault_injection_is_refused_on_a_can_socket(settings):
    try:
        can_sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except (OSError, AttributeError) as e:
        pytest.skip(f"no CAN sockets on this machine: {e}")
    try:
        core = rtcore.Core(settings, can_sock.fileno())
        assert core.lib.rt_inject_stall(core.handle, 1_000_000) == -1
        assert core.lib.rt_inject_busy(core.handle, 1) == -1
        core.close()
    finally:
        can_sock.close()


@pytest.mark.parametrize("kind", STREAMS)
def test_after_a_fault_and_reset_a_valve_change_starts_from_the_safe_outputs(settings, cfg, kind):
    """The cell's arm keeps the outputs it asked for: after a fault the loop made them safe, and the first change
    after the reset must not extend the cylinder or run the belt again because they were on before the fault."""
    from app.cell.arm import LoopArm

    rig = _rig(settings, cfg, kind)
    try:
        arm = LoopArm(rig.loop)
        for name in ("gripper", "push", "belt"):
            arm.set_valve(name, True)
        rig.advance(0.02)
        rig.loop.request_stop("test: a fault mid-push")
        rig.wait_for(lambda st: st.mode is Mode.FAULTED, 1.0)
        arm.stop("test: a fault mid-push")  # what the cycle's one fault path asks of the arm
        rig.loop.reset()
        rig.wait_for(lambda st: st.mode is Mode.HOLDING and st.fault is None, 1.0)
        arm.set_valve("gripper", False)  # start opens the jaws
        rig.advance(0.02)
        assert not rig.loop.status.valves.cylinder_extended and not rig.loop.status.valves.belt_running
        assert rig.sim.io.outputs == 0
    finally:
        rig.close()
