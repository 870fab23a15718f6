"""The control package's parts on their own: configuration, clock, CiA 402 decoding, setpoint checks, the stop
ramp, valves."""

from pathlib import Path

import numpy as np
import pytest

from app import config
from app.control import cia402
from app.control.cia402 import State
from app.control.clock import ManualClock, Ticker
from app.control.master import frame_bits
from app.control.settings import ControlSettings
from app.control.supervisor import SetpointGuard, StopRamp
from app.control.valves import GpioValves, ValveOutputs
from app.kinematics.model import ArmModel
from app.planning import moves, planner


@pytest.fixture(scope="module")
def settings(cfg) -> ControlSettings:
    return ControlSettings.from_config(cfg)


def _load(tmp_path: Path, old: str, new: str) -> ControlSettings:
    text = config.DEFAULT_PATH.read_text(encoding="utf-8")
    assert old in text
    p = tmp_path / "cell.toml"
    p.write_text(text.replace(old, new, 1), encoding="utf-8")
    return ControlSettings.from_config(config.load(p))


def test_shipped_bus_is_the_design_default(settings):
    assert settings.bus.nodes == (1, 2, 3, 4, 5, 6)
    assert settings.period == 0.004 and settings.bus.bitrate == 1_000_000
    assert settings.valves.backend == "canopen" and settings.valves.node == 7
    assert settings.missed_deadline_window == 250


@pytest.mark.parametrize(("old", "new", "key", "expected"), [
    ("nodes = [1, 2, 3, 4, 5, 6]", "nodes = [1, 2, 3, 4, 5]", "bus.drives.nodes", "6 distinct"),
    ("nodes = [1, 2, 3, 4, 5, 6]", "nodes = [1, 2, 3, 4, 5, 5]", "bus.drives.nodes", "6 distinct"),
    ("nodes = [1, 2, 3, 4, 5, 6]", "", "bus.drives.nodes", "missing"),
    ("counts_per_rad = [2524152.0", "counts_per_rad = [0.0", "bus.drives.counts_per_rad", "positive"),
    ("counts_per_rad = [2524152.0", "counts_per_rad = [-5.0", "bus.drives.counts_per_rad", "positive"),
    ("sync_period = 0.004", "sync_period = 0", "bus.sync_period", "positive"),
    ("sync_period = 0.004", "sync_period = -0.004", "bus.sync_period", "positive"),
    ("bitrate = 1000000", "bitrate = 0", "bus.bitrate", "integer"),
    ("master_node = 127", "master_node = 3", "bus.master_node", "no drive uses"),
    ("node_heartbeat = 0.020", "node_heartbeat = 0.060", "bus.node_heartbeat", "shorter than"),
    ('sync_source = "auto"', 'sync_source = "kernel"', "bus.sync_source", "one of"),
    ("node = 7", "node = 2", "valves.canopen.node", "no drive"),
    ("node = 7", "", "valves.canopen.node", "missing"),
    ("deadline = 0.002", "deadline = 0.005", "control.deadline", "at most"),
])
def test_bad_control_sections_name_file_and_key(tmp_path, old, new, key, expected):
    with pytest.raises(config.ConfigError) as e:
        _load(tmp_path, old, new)
    assert e.value.key == key
    assert str(tmp_path / "cell.toml") in str(e.value) and expected in str(e.value)


def test_joint_scale_round_trips_counts(settings):
    scale = settings.bus.scale
    q = np.array([0.3, -1.2, 2.0, -3.0, 1.5, 6.0])
    counts = scale.to_counts(q)
    assert all(isinstance(c, int) for c in counts)
    assert np.allclose(scale.to_rad(counts), q, atol=1.0 / min(scale.counts_per_rad))


def test_ticker_keeps_absolute_deadlines_and_skips_what_it_missed():
    clock = ManualClock(0)
    ticker = Ticker(clock, 4_000_000, 4_000_000)
    dues = []
    for _ in range(1000):
        due, skipped = ticker.wait()
        assert skipped == 0
        dues.append(due)
        clock.advance(123_456)  # the cycle's work
    assert dues == [4_000_000 * (k + 1) for k in range(1000)]  # no drift
    clock.advance(10_000_000)  # a stall: now 6.1 ms past the next slot
    due, skipped = ticker.wait()
    assert skipped == 1 and due == 4_000_000 * 1002  # that slot is given up, the one after runs late
    assert ticker.wait() == (due + 4_000_000, 0)  # then back on the grid, not a burst
    assert clock.now_ns() == due + 4_000_000


@pytest.mark.parametrize(("word", "state"), [
    (0x0250, State.SWITCH_ON_DISABLED), (0x0231, State.READY), (0x0233, State.SWITCHED_ON),
    (0x0237, State.OPERATION_ENABLED), (0x1237, State.OPERATION_ENABLED), (0x0217, State.QUICK_STOP_ACTIVE),
    (0x021F, State.FAULT_REACTION), (0x0218, State.FAULT), (0x0208, State.FAULT), (0x0000, State.NOT_READY),
])
def test_statusword_decoding(word, state):
    assert cia402.state_of(word) is state


def test_controlwords_walk_a_drive_to_operation_enabled():
    assert cia402.towards_enabled(State.SWITCH_ON_DISABLED, 0) == cia402.CW_SHUTDOWN
    assert cia402.towards_enabled(State.READY, cia402.CW_SHUTDOWN) == cia402.CW_SWITCH_ON
    assert cia402.towards_enabled(State.SWITCHED_ON, cia402.CW_SWITCH_ON) == cia402.CW_ENABLE_OPERATION
    assert cia402.towards_enabled(State.QUICK_STOP_ACTIVE, cia402.CW_QUICK_STOP) == cia402.CW_ENABLE_OPERATION
    # A fault resets on a rising edge of bit 7: the bit toggles while the drive stays in Fault.
    words = [0]
    for _ in range(4):
        words.append(cia402.towards_enabled(State.FAULT, words[-1]))
    assert [w & cia402.CW_FAULT_RESET for w in words[1:]] == [0x80, 0, 0x80, 0]


def test_guard_passes_a_planned_move_sampled_as_the_loop_plays_it(cfg, settings):
    model = ArmModel.from_config(cfg)
    traj = planner.plan(model, moves.standard_move(cfg, model), "pso").trajectory
    guard = SetpointGuard(settings.limits, settings.period)
    _, q, _, _ = traj.grid(1 / settings.period)
    prev2 = prev = q[0]
    for x in q:
        assert guard.check(x, prev, prev2) is None
        prev2, prev = prev, x


def test_guard_refuses_range_step_acceleration_and_nan(settings):
    guard = SetpointGuard(settings.limits, settings.period)
    q = np.zeros(6)
    step = settings.limits.velocity * settings.period
    out = q.copy()
    out[2] = settings.limits.upper[2] + 0.01
    assert "outside" in guard.check(out, out, out)
    assert "v_max" in guard.check(q + 1.01 * step, q, q - step)
    # Full speed from rest in one cycle: within v_max, far beyond a_max.
    assert "a_max" in guard.check(q + 0.9 * step, q, q)
    assert "not finite" in guard.check(np.full(6, np.nan), q, q)


def test_stop_ramp_stops_on_the_path_within_the_acceleration_limits(settings):
    lim, dt = settings.limits, settings.period
    q0 = np.zeros(6)
    v = np.array([1.2, -0.8, 0.3, 2.5, 0.0, -3.0])
    ramp = StopRamp(q0, v, lim.acceleration, dt)
    assert ramp.n == int(np.ceil(np.max(np.abs(v) / lim.acceleration) / dt - 1e-9))
    qs = [q0 - v * dt, q0]
    while not ramp.done:
        qs.append(ramp.next())
    qs.append(ramp.next())  # at rest it stays
    qs = np.array(qs)
    steps = np.diff(qs, axis=0)
    assert np.all(np.abs(np.diff(steps, axis=0)) <= lim.acceleration * dt**2 * (1 + 1e-9))
    assert np.all(np.abs(steps) <= np.abs(v) * dt + 1e-12)
    assert np.allclose(steps[-1], 0.0)
    travel = qs[-1] - q0
    assert np.allclose(travel / np.linalg.norm(travel), v / np.linalg.norm(v))  # along the line it moved


def test_safe_valves_keep_the_grip_and_clear_the_arm():
    held = ValveOutputs(gripper_closed=True, cylinder_extended=True, belt_running=True)
    assert held.safe() == ValveOutputs(gripper_closed=True, cylinder_extended=False, belt_running=False)
    assert ValveOutputs(gripper_closed=False, cylinder_extended=True).safe().gripper_closed is False


class FakeGpio:
    BOARD, OUT, IN, LOW, HIGH = "board", "out", "in", 0, 1

    def __init__(self) -> None:
        self.mode, self.setup_calls, self.writes, self.levels = None, {}, [], {}

    def setmode(self, mode):
        self.mode = mode

    def setup(self, pin, direction, initial=None):
        self.setup_calls[pin] = (direction, initial)

    def output(self, pin, value):
        self.writes.append((pin, value))

    def input(self, pin):
        return self.levels.get(pin, self.LOW)

    def cleanup(self):
        self.setup_calls.clear()


def test_gpio_valves_drive_pins_and_read_the_estop(tmp_path):
    s = _load(tmp_path, 'backend = "canopen"', 'backend = "gpio"')
    io = s.valves.io
    gpio = FakeGpio()
    valves = GpioValves(io, gpio)
    assert gpio.mode == gpio.BOARD
    assert gpio.setup_calls[io.gripper] == (gpio.OUT, gpio.LOW) and gpio.setup_calls[io.estop_ok][0] == gpio.IN
    valves.apply(ValveOutputs(gripper_closed=True, belt_running=True), 0)
    valves.apply(ValveOutputs(gripper_closed=True, belt_running=True), 1)  # unchanged: no writes
    assert sorted(gpio.writes) == sorted([(io.gripper, 1), (io.cylinder, 0), (io.belt, 1)])
    assert valves.inputs().estop_released is False  # low: pressed, or a broken wire
    gpio.levels[io.estop_ok] = gpio.HIGH
    gpio.levels[io.gripper_closed] = gpio.HIGH
    assert valves.inputs().estop_released is True and valves.inputs().gripper_closed is True
    valves.close()
    assert gpio.setup_calls == {}


def test_frame_bits_estimate():
    assert frame_bits(0) == 47
    assert frame_bits(8) == pytest.approx(47 + 76.8)
