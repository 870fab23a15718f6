"""The [bus], [valves] and [control] sections of the cell configuration, read once into frozen values.

A bad section fails at start with the file and the key (app.config.ConfigError), never in the loop.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from app.config import CellConfig, ConfigError, Reader, toml

SYNC_SOURCES = ("auto", "loop", "periodic")
RT_CORES = ("auto", "c", "python")
VALVE_BACKENDS = ("canopen", "gpio")
INT32 = 2**31
HOST_TIMEOUT = 0.5  # s: [control] host_timeout where a file has none


def _node_ids(r: Reader, key: str, n: int) -> tuple[int, ...]:
    what = f"a list of {n} distinct CANopen node-IDs (1..127)"
    v = r.table.get(key)
    ok = (isinstance(v, list) and len(v) == n and len(set(v)) == n
          and all(isinstance(x, int) and not isinstance(x, bool) and 1 <= x <= 127 for x in v))
    if not ok:
        raise ConfigError(r.path, f"{r.prefix}{key}", what + (" (missing)" if v is None else ""), v)
    return tuple(v)


def _node_id(r: Reader, key: str) -> int:
    v = r.integer(key)
    if v > 127:
        raise ConfigError(r.path, f"{r.prefix}{key}", "a CANopen node-ID (1..127)", v)
    return v


def _bit(r: Reader, key: str) -> int:
    v = r.integer(key, minimum=0)
    if v > 7:
        raise ConfigError(r.path, f"{r.prefix}{key}", "a bit of the 8-bit I/O byte (0..7)", v)
    return v


def _choice(r: Reader, key: str, choices: tuple[str, ...]) -> str:
    v = r.string(key)
    if v not in choices:
        raise ConfigError(r.path, f"{r.prefix}{key}", f"one of {', '.join(choices)}", v)
    return v


@dataclass(frozen=True)
class JointScale:
    """Joint radians ↔ drive encoder counts: counts = offset + counts_per_rad · q (drive 0x607E does polarity)."""

    counts_per_rad: tuple[float, ...]
    offset_counts: tuple[int, ...]

    def to_counts(self, q: Sequence[float]) -> list[int]:
        return [int(round(o + c * x)) for o, c, x in zip(self.offset_counts, self.counts_per_rad, q, strict=True)]

    def to_rad(self, counts: Sequence[int]) -> np.ndarray:
        return np.array([(n - o) / c for o, c, n in zip(self.offset_counts, self.counts_per_rad, counts,
                                                       strict=True)])


@dataclass(frozen=True)
class BusSettings:
    interface: str
    channel: str
    bitrate: int
    period: float  # s: SYNC and control period
    sync_source: str
    master_node: int
    master_heartbeat: float  # s between our heartbeats
    node_heartbeat: float  # s: what every node is told to produce
    heartbeat_timeout: float  # s: consumer time, ours for every node and every node's for us
    sdo_timeout: float
    boot_timeout: float
    nodes: tuple[int, ...]  # drive of joint 1..6
    scale: JointScale
    # one EDS per drive, checked against what we configure
    eds: tuple[str, ...] | None = field(metadata=toml(table="bus.drives"))
    # EMCY codes that are warnings (logged, not latched) with register 0
    emcy_warnings: tuple[int, ...] = field(default=(), metadata=toml())


@dataclass(frozen=True)
class IoMap:
    """Where each valve and input sits: output bits of a CiA 401 byte, or Jetson.GPIO BOARD pins.

    Inputs are None where not fitted. estop_ok is high while the hardwired e-stop is released, so a broken
    wire reads as pressed.
    """

    gripper: int
    cylinder: int
    belt: int
    gripper_closed: int | None
    estop_ok: int | None


@dataclass(frozen=True)
class ValveSettings:
    backend: str  # "canopen": outputs 0x6200 sub 1, inputs 0x6000 sub 1 of node; "gpio": Jetson.GPIO pins
    node: int | None
    io: IoMap
    refresh: float  # s: outputs are re-sent at least this often


@dataclass(frozen=True)
class Limits:
    lower: np.ndarray
    upper: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray


@dataclass(frozen=True)
class ControlSettings:
    bus: BusSettings
    valves: ValveSettings
    limits: Limits
    following_error: float  # rad
    feedback_timeout: int  # cycles without a drive's TPDO before it counts as lost
    max_missed_deadlines: int  # within missed_deadline_window cycles
    missed_deadline_window: int
    deadline: float  # s after a cycle's scheduled start by which its frames are on the bus
    enable_timeout: float  # s for every drive to reach Operation Enabled
    realtime_priority: int  # SCHED_FIFO priority of the control thread; 0 = leave the scheduler alone
    gil_switch_interval: float  # s: sys.setswitchinterval for the whole process while the loop runs
    rt_core: str = "auto"  # the setpoint stream: "c" (app.control.rtcore), "python" (app.control.loop), "auto"
    # s: the longest the cell may go without calling in, once it has
    host_timeout: float = field(default=HOST_TIMEOUT, metadata=toml(positive=True))

    @property
    def period(self) -> float:
        return self.bus.period

    @classmethod
    def from_config(cls, cfg: CellConfig) -> ControlSettings:
        bus = _bus(cfg.section("bus"))
        valves = _valves(cfg.section("valves"))
        if valves.node is not None and valves.node in (*bus.nodes, bus.master_node):
            raise ConfigError(cfg.path, "valves.canopen.node", "a node-ID no drive and not the master uses",
                              valves.node)
        c = cfg.section("control")
        deadline = c.number("deadline", positive=True)
        if deadline > bus.period:
            raise ConfigError(c.path, f"{c.prefix}deadline", f"at most bus.sync_period ({bus.period} s)", deadline)
        window = c.number("missed_deadline_window", positive=True)
        arm = cfg.arm
        return cls(
            bus=bus,
            valves=valves,
            limits=Limits(lower=arm.joint_min.copy(), upper=arm.joint_max.copy(),
                          velocity=arm.max_velocity.copy(), acceleration=arm.max_acceleration.copy()),
            following_error=c.number("following_error", positive=True),
            feedback_timeout=c.integer("feedback_timeout_cycles"),
            max_missed_deadlines=c.integer("max_missed_deadlines"),
            missed_deadline_window=max(1, round(window / bus.period)),
            deadline=deadline,
            enable_timeout=c.number("enable_timeout", positive=True),
            realtime_priority=c.integer("realtime_priority", minimum=0),
            gil_switch_interval=c.number("gil_switch_interval", positive=True),
            rt_core=_choice(c, "rt_core", RT_CORES),
            host_timeout=c.number("host_timeout", positive=True) if c.has("host_timeout") else HOST_TIMEOUT,
        )


def _bus(r: Reader) -> BusSettings:
    period = r.number("sync_period", positive=True)
    hb_timeout = r.number("heartbeat_timeout", positive=True)
    node_hb = r.number("node_heartbeat", positive=True)
    master_hb = r.number("master_heartbeat", positive=True)
    for key, v in (("node_heartbeat", node_hb), ("master_heartbeat", master_hb)):
        if v >= hb_timeout:
            raise ConfigError(r.path, f"{r.prefix}{key}", "shorter than bus.heartbeat_timeout", v)
        if round(v * 1000) < 1:
            raise ConfigError(r.path, f"{r.prefix}{key}", "at least 0.001 s (CANopen counts heartbeats in ms)", v)
    if master_hb < period:
        raise ConfigError(r.path, f"{r.prefix}master_heartbeat", "at least bus.sync_period (sent by the loop)",
                          master_hb)
    d = r.section("drives")
    nodes = _node_ids(d, "nodes", 6)
    counts = d.vector("counts_per_rad", 6, positive=True)
    offsets = d.vector("offset_counts", 6)
    if np.any(np.abs(offsets) >= INT32) or np.any(offsets != np.round(offsets)):
        raise ConfigError(d.path, f"{d.prefix}offset_counts", "whole numbers of counts within int32", offsets.tolist())
    eds = None
    if d.has("eds"):
        v = d.table["eds"]
        if not (isinstance(v, list) and len(v) == 6 and all(isinstance(x, str) and x for x in v)):
            raise ConfigError(d.path, f"{d.prefix}eds", "a list of 6 EDS file paths (one per drive)", v)
        eds = tuple(v)
    master = _node_id(r, "master_node")
    if master in nodes:
        raise ConfigError(r.path, f"{r.prefix}master_node", "a node-ID no drive uses", master)
    return BusSettings(
        interface=r.string("interface"),
        channel=r.string("channel"),
        bitrate=r.integer("bitrate"),
        period=period,
        sync_source=_choice(r, "sync_source", SYNC_SOURCES),
        master_node=master,
        master_heartbeat=master_hb,
        node_heartbeat=node_hb,
        heartbeat_timeout=hb_timeout,
        sdo_timeout=r.number("sdo_timeout", positive=True),
        boot_timeout=r.number("boot_timeout", positive=True),
        nodes=nodes,
        scale=JointScale(tuple(float(x) for x in counts), tuple(int(x) for x in offsets)),
        eds=eds,
        emcy_warnings=_emcy_codes(r, "emcy_warnings") if r.has("emcy_warnings") else (),
    )


def _emcy_codes(r: Reader, key: str) -> tuple[int, ...]:
    v = r.table[key]
    if not (isinstance(v, list) and len(v) <= 32
            and all(isinstance(x, int) and not isinstance(x, bool) and 0x1000 <= x <= 0xFFFF for x in v)):
        raise ConfigError(r.path, f"{r.prefix}{key}", "a list of at most 32 EMCY error codes (0x1000..0xFFFF)", v)
    return tuple(v)


def _io_map(r: Reader, read: Callable[[Reader, str], int]) -> IoMap:
    outputs = {k: read(r, k) for k in ("gripper", "cylinder", "belt")}
    if len(set(outputs.values())) != 3:
        raise ConfigError(r.path, f"{r.prefix}gripper", "three distinct outputs (gripper, cylinder, belt)",
                          list(outputs.values()))
    inputs = {k: read(r, k) if r.has(k) else None for k in ("gripper_closed", "estop_ok")}
    return IoMap(**outputs, **inputs)


def _pin(r: Reader, key: str) -> int:
    return r.integer(key)


def _valves(r: Reader) -> ValveSettings:
    backend = _choice(r, "backend", VALVE_BACKENDS)
    sub = r.section(backend)
    return ValveSettings(
        backend=backend,
        node=_node_id(sub, "node") if backend == "canopen" else None,
        io=_io_map(sub, _bit if backend == "canopen" else _pin),
        refresh=r.number("refresh", positive=True),
    )
