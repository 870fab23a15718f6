"""The twin as a plant: what the hardware would be, handed to the cell's one assembly as parts.

Parts: the simulated drives and I/O node on a virtual CAN wire (`bus`, `clock`), the simulated LeTMC-520
(`source`, rendering the world through the twin's true camera) and the world itself. The world answers what
the cell does as the hardware would: it reads the drives' measured joints and the I/O node's outputs (never
the cell's own state), the jaws close on a cutting or on nothing, the push sticks what the jaws hold, and
the I/O node's gripper-closed input says which.

Two ways to run, as the cell's two schedulers need:
- lockstep (`threaded=False`): nothing runs by itself; the scheduler calls `step(t)` once a control period
  after the control loop's cycle, and `source.read()` when a frame is due, on simulated time.
- threaded: the drives and the world on their own thread (the world reacts between the wire's frames), the
  camera rendering at its rate on the wall clock. A reader that cannot take every frame gets the newest
  slot, as from a real camera; `source.kept()` says what share it took.
"""

from __future__ import annotations

import atexit
import contextlib
import logging
import multiprocessing
import socket
import sys
import threading
import time
from dataclasses import dataclass, replace

import numpy as np

from app.calibration import CameraInfo
from app.config import CellConfig
from app.control.clock import Clock, ManualClock, MonotonicClock
from app.control.loop import realtime
from app.control.settings import ControlSettings
from app.kinematics.fk import fk
from app.kinematics.model import ArmModel
from app.perception.frame import Frame
from app.perception.source import CameraError
from app.sim import child, render, truth
from app.sim.cuttings import PAPER, Variety
from app.sim.drives import SYNC_WATCHDOG, SimulatedDrives, pumped
from app.sim.world import Held, World, WorldConfig

log = logging.getLogger("sim")

# In real time on a shared machine the twin allows more than the line. The setpoint stream is off the GIL
# (the real-time core), but the simulated drives are Python in the twin's process, where the renderer holds
# the GIL for tens of ms at a time, and a virtual machine whose cores other work shares stalls any thread now
# and then: measured here, a bare native thread at SCHED_FIFO woke from 4 ms sleeps up to 7-22 ms late
# (`bench stream` prints it as host_wake_*), the core's own cycle starts have been seen 106 ms apart, and the
# twin's drives silent for over 100 ms while the core streamed on time, both beside two busy neighbours. So
# the threaded twin counts a cycle late only past a whole period, latches only when half the window is late,
# gives its drives 250 missing SYNCs (1 s) rather than 2 before they drop the master, both sides 1 s of
# silence (heartbeats, 250 cycles without a position) rather than 50 ms and 3 cycles, and a following error
# of 0.15 rad rather than 0.05 (a position 17 ms stale reads as 0.05 rad at J4's 3 rad/s). EMCY, the drives'
# states and every other check are the line's.
THREADED_DEADLINE_SHARE = 1.0  # of the period
THREADED_MISSED_SHARE = 0.5  # of the missed-deadline window
THREADED_SYNC_WATCHDOG = 250  # periods
THREADED_HEARTBEAT_TIMEOUT = 1.0  # s
THREADED_FEEDBACK_CYCLES = 250
THREADED_FOLLOWING_ERROR = 0.15  # rad
# SCHED_FIFO for the twin's drives (and the Python loop, where it is the stream) where [control] asks for
# none, so that a core other processes share does not hold them off (refused: a warning). The real-time core
# keeps its own 80, above the drives.
THREADED_PRIORITY = 50


@dataclass(frozen=True)
class SimConfig:
    cuttings: int = 32
    seed: int = 0
    disordered: bool = False
    frame_rate: float = 5.0
    perception_latency: float = 0.06  # s: TensorRT fp16 YOLOv5s on the Orin Nano, capture to tracks (lockstep)
    time_limit: float = 600.0  # simulated seconds
    drop_probability: float = 0.002  # a cutting slipping from closed jaws on the way to the tray
    nudge_probability: float = 0.0  # a cutting pushed aside by the closing jaws (a miss; it lies on)
    # Ordered (singulated): m of clear belt between one cutting's extent, leaves included, and the next's, drawn
    # uniformly; disordered: m from one cutting's petiole to the next's (app.sim.world.WorldConfig)
    feed_clear: tuple[float, float] = (0.02, 0.08)
    feed_gap: tuple[float, float] = (0.08, 0.16)
    # Share of the feed that is unfit (too short, too long, broken, crossed pairs: app.sim.world.UNFIT): the
    # cell's grading should leave them on the belt
    unfit: float = 0.1
    # The cuttings' variety (leaf colour, stem thickness): the paper's, or another the detector was not trained on
    variety: Variety = PAPER


def twin_control(cfg: CellConfig, threaded: bool) -> ControlSettings:
    """[control] as the twin runs it: the line's in lockstep; in real time with the THREADED_* allowances."""
    control = ControlSettings.from_config(cfg)
    if not threaded:
        return control
    from app.control import rtcore

    python_loop = control.rt_core == "python" or rtcore.why_not() is not None
    return replace(control, deadline=THREADED_DEADLINE_SHARE * control.period,
                   realtime_priority=control.realtime_priority or (THREADED_PRIORITY if python_loop else 0),
                   max_missed_deadlines=max(control.max_missed_deadlines,
                                            round(THREADED_MISSED_SHARE * control.missed_deadline_window)),
                   feedback_timeout=max(control.feedback_timeout, THREADED_FEEDBACK_CYCLES),
                   following_error=max(control.following_error, THREADED_FOLLOWING_ERROR),
                   bus=replace(control.bus, heartbeat_timeout=max(control.bus.heartbeat_timeout,
                                                                  THREADED_HEARTBEAT_TIMEOUT)))


def drive_priority(control: ControlSettings) -> int:
    """SCHED_FIFO of the threaded twin's drives: [control]'s, else THREADED_PRIORITY."""
    return control.realtime_priority or THREADED_PRIORITY


class WorldClock:
    """The world's time: the cell's in lockstep; in real time the wall clock since the operator's start."""

    def __init__(self) -> None:
        self._wall0: float | None = None

    def start(self, wall: float) -> None:
        self._wall0 = wall

    def at(self, wall: float) -> float:
        return 0.0 if self._wall0 is None else max(0.0, wall - self._wall0)


class TwinCamera:
    """The simulated LeTMC-520 as a FrameSource. In lockstep a read renders the world now; in real time a read
    waits for the camera's next frame slot on the wall clock (a reader that is late gets the newest slot, as a
    camera drops the frames no one took), and the stamp is the slot's time on the cell's clock."""

    def __init__(self, plant: TwinPlant, renderer: render.Renderer, rng: np.random.Generator,
                 frame_rate: float) -> None:
        self.plant, self.renderer, self.rng = plant, renderer, rng
        self.camera: CameraInfo = renderer.cam
        self.period = 1.0 / frame_rate
        self.truths: list = []
        self.truth_sink = None  # a Sink that records each frame's truth (/sim/truth), lockstep only
        self._seq = 0
        self._closed = threading.Event()
        self._next: float | None = None
        self.taken = 0  # real time: frames read, against the slots the camera had (`kept()`)

    def read(self, timeout: float = 1.0) -> Frame | None:
        p = self.plant
        if p.threaded:
            stamp = self._wait_slot(timeout)
            world_t = p.world_clock.at(stamp)
        else:
            stamp = world_t = p.t
        with p.lock:
            p.world.advance(world_t)
            placed = p.world.truth()
            unfit = dict(p.world.unfit)
        frame, truths = self.renderer.render(placed, self.rng, stamp=stamp, seq=self._seq,
                                             belt_offset=p.world.belt_pos)
        self.truths = [replace(t, kind=unfit.get(t.ident, "fit")) for t in truths]
        if self.truth_sink is not None:
            self.truth_sink.truth(stamp, self._seq, self.truths)
        self._seq += 1
        return frame

    def _wait_slot(self, timeout: float) -> float:
        now = time.monotonic()
        if self._next is None:
            self._next = self._first = now
        elif now > self._next + self.period:  # late: the slots missed are gone
            self._next += self.period * int((now - self._next) / self.period)
        if self._next - now > timeout:
            raise CameraError(f"the simulated camera's next frame is {self._next - now:.1f} s away")
        if self._closed.wait(max(0.0, self._next - now)):
            raise CameraError("the simulated camera was closed")
        slot = self._next
        self._next += self.period
        self.taken += 1
        return slot

    def kept(self) -> float | None:
        """Real time: the share of the camera's frames the reader took (a slow reader skips the others)."""
        if self._next is None or self._next <= self._first + self.period:
            return None
        return self.taken / round((self._next - self._first) / self.period)

    def close(self) -> None:
        self._closed.set()


def world_config(cfg: CellConfig, sc: SimConfig) -> WorldConfig:
    """The twin's world for a run: the cell's belt, the run's feed and its mishaps."""
    return WorldConfig(belt_speed=cfg.belt.speed, belt_ramp_s=cfg.belt.ramp_s, disordered=sc.disordered,
                       drop_probability=sc.drop_probability, nudge_probability=sc.nudge_probability,
                       feed_clear=sc.feed_clear, feed_gap=sc.feed_gap, unfit=sc.unfit, variety=sc.variety)


class TwinPlant:
    """The drives, I/O node, camera and world of the twin; the parts the assembly is built from."""

    def __init__(self, cfg: CellConfig, sc: SimConfig, threaded: bool = False,
                 wire: socket.socket | None = None) -> None:
        """threaded: in real time, the drives on their own thread; wire: their end of a socket to the master in
        another process (TwinProcess), else the virtual channel whose master end is `bus`."""
        self.cfg, self.sc, self.threaded = cfg, sc, threaded
        self.control = control = twin_control(cfg, threaded)
        if self.control.valves.backend != "canopen":
            raise ValueError('the twin has its valves on a CiA 401 node: valves.backend = "canopen"')
        self.model = ArmModel.from_config(cfg)
        self.scale = self.control.bus.scale
        self.world = World(cfg, world_config(cfg, sc), np.random.default_rng(sc.seed + 1))
        # The belt already carries cuttings up to just before the pick zone, as on a line that runs.
        self.world.prefill(cfg.belt.pick_x[0] - 0.02)
        self.world.feed(sc.cuttings * 3)
        self.lock = threading.Lock()  # the world, between the plant's thread and the camera's reader
        self.world_clock = WorldClock()
        self.t = 0.0  # lockstep: the world's time, set by step()
        self.clock: Clock = MonotonicClock() if threaded else ManualClock(1_000_000_000)
        self.drives = SimulatedDrives(control, self.model.home, self.clock,
                                      realtime_priority=drive_priority(control) if threaded else 0,
                                      sync_watchdog=THREADED_SYNC_WATCHDOG if threaded else SYNC_WATCHDOG,
                                      wire=wire)
        self.bus = self.drives.master_bus
        # The twin's camera is the true one; the cell computes with what `python -m calib sim` measured of it.
        rend = render.Renderer(truth.CAMERA, truth.T_BASE_CAMERA, cfg.belt.height, seed=sc.seed)
        self.source = TwinCamera(self, rend, np.random.default_rng(sc.seed + 2), sc.frame_rate)
        self.held: Held | None = None
        self.results: list[dict] = []  # per insertion: the world's truth of it
        self.grasps: list[tuple[bool, bool]] = []  # per close of the jaws: (on a moving belt, a cutting held)
        self._outputs = 0
        self._drop_at: float | None = None
        self._meet_at: float | None = None  # when the closing jaws meet the stem (the valve closed them before)
        self._grasp_err: list[float] = []
        if threaded:
            self.drives.after_frames = self._react_now
            self.drives.start()

    # ---- time ---------------------------------------------------------------------------------------

    def start_world(self) -> None:
        """Real time: the world's clock starts now (the belt moves from here on)."""
        self.world_clock.start(time.monotonic())

    def world_time(self) -> float:
        return self.world_clock.at(time.monotonic()) if self.threaded else self.t

    def booting(self) -> contextlib.AbstractContextManager:
        """While the master boots: in lockstep the drives pumped on simulated time (drives.pumped); in real
        time they answer on their own thread."""
        return contextlib.nullcontext() if self.threaded else pumped(self.drives, self.clock)

    def at(self, t: float) -> None:
        """Lockstep: the world's time is t (a frame read now renders it then)."""
        self.t = t

    def step(self, t: float) -> None:
        """Lockstep: the drives take this period's frames, the world answers the outputs at time t."""
        self.t = t
        self.drives.step()
        self._react(t)

    def _react_now(self) -> None:
        self._react(self.world_clock.at(time.monotonic()))

    # ---- the world's answer -------------------------------------------------------------------------

    def _tool(self) -> np.ndarray:
        q = self.scale.to_rad([d.position for d in self.drives.drives])
        return fk(self.model, q)

    def _react(self, now: float) -> None:
        io = self.drives.io
        out, was = io.outputs, self._outputs
        bits = self.control.valves.io
        closed, was_closed = out >> bits.gripper & 1, was >> bits.gripper & 1
        pushed, was_pushed = out >> bits.cylinder & 1, was >> bits.cylinder & 1
        belt, was_belt = out >> bits.belt & 1, was >> bits.belt & 1
        self._outputs = out
        if out == was and (self._drop_at is None or now < self._drop_at) and (
                self._meet_at is None or now < self._meet_at):
            return
        with self.lock:
            if belt != was_belt:
                self.world.set_belt(now, bool(belt))
            if closed and not was_closed:
                # The jaws take close_s to meet the stem: the grasp is decided then, with the tool where the drives
                # put it and the stem where the belt carried it meanwhile.
                self._meet_at = now + self.world.wc.jaw_close_s
            if self._meet_at is not None and now >= self._meet_at and closed:
                self._meet_at = None
                tool = self._tool()
                self.world.advance(now)
                before = {p.ident: p.petiole(self.world.cfg.belt.height) for p in self.world.on_belt}
                self.held = self.world.grasp(tool)
                io.jaws_shut = self.held is None
                self.grasps.append((self.world.belt.gain(now) > 0.0, self.held is not None))
                if self.held is not None:
                    self._grasp_err = (tool[:3, 3] - before[self.held.placed.ident]).tolist()
                    # A cutting slipping from the jaws does so on the way, half a second after the grasp.
                    self._drop_at = now + 0.5 if self.world.dropped() else None
            if pushed and not was_pushed and self.held is not None:
                self.results.append({"ident": self.held.placed.ident, "grasp_error": self._grasp_err,
                                     **self.world.insert(self.held, self._tool())})
            if not closed and was_closed:
                self.held, io.jaws_shut, self._meet_at = None, False, None
            if self.held is not None and self._drop_at is not None and now >= self._drop_at:
                log.info("the cutting fell from the gripper")
                self.held, io.jaws_shut, self._drop_at = None, True, None

    def passed(self, now: float) -> int:
        """Cuttings that left the belt unstuck by time now."""
        with self.lock:
            self.world.advance(now)
            return len(self.world.fell)

    def close(self) -> None:
        self.source.close()
        self.drives.close()


# ---- the twin in a process of its own ------------------------------------------------------------------

class TwinProcess:
    """The threaded twin as a line's hardware is to the cell: another process. Its drives and I/O node answer
    over a socket carrying struct can_frame (app.control.fdbus), its world reacts there, and its camera renders
    there, into shared memory, when the cell's perception thread asks for a frame. The cell's process keeps
    the detector, the planner and the control loop, and their GIL, to itself."""

    threaded = True

    def __init__(self, cfg: CellConfig, sc: SimConfig) -> None:
        from multiprocessing import shared_memory

        from app.control.fdbus import FdBus, pair

        self.cfg, self.sc = cfg, sc
        self.control = twin_control(cfg, True)
        self.clock: Clock = MonotonicClock()
        cam = truth.CAMERA
        self._shape = (cam.height, cam.width)
        self._lock = threading.Lock()
        self._closed = False
        self._broken: str | None = None  # the request channel is out of step: nothing more is asked
        self._proc = None
        self._t0: float | None = None
        self._shm = shared_memory.SharedMemory(create=True, size=cam.height * cam.width * 5)
        # Closed before multiprocessing's own exit hook, which would wait for ever on a child that ignores
        # SIGTERM: whoever forgets close() still ends the twin.
        atexit.register(self.close)
        ours, theirs = pair()
        try:
            ctx = multiprocessing.get_context("spawn")  # never fork a process that holds torch's threads
            self._conn, child = ctx.Pipe()
            self._proc = ctx.Process(target=_plant_main, args=(cfg, sc, theirs, child, self._shm.name),
                                     daemon=True, name="cuttage-twin")
            self._proc.start()
            theirs.close()
            child.close()
            try:
                ready = self._conn.poll(60.0) and self._conn.recv()
            except (EOFError, OSError):
                ready = None
            if ready != ("ready",):
                raise RuntimeError(f"the twin's process did not start: {ready!r}")
            self.bus = FdBus(ours, channel="twin")
        except BaseException:
            ours.close()
            theirs.close()
            self.close()
            raise
        self.source = RemoteCamera(self)

    def _call(self, *request: object, timeout: float = 10.0) -> object:
        with self._lock:
            return self._ask(request, timeout)

    def _ask(self, request: tuple, timeout: float) -> object:
        """One request, its reply (the caller holds the lock). After a reply that did not come in time the
        channel is out of step (the late reply would answer the next request): nothing more is asked."""
        if self._broken:
            raise RuntimeError(self._broken)
        self._conn.send(request)
        if not self._conn.poll(timeout):
            self._broken = f"the twin's process did not answer {request[0]!r} within {timeout:g} s"
            raise TimeoutError(self._broken)
        kind, value = self._conn.recv()
        if kind == "error":
            raise RuntimeError(f"the twin's process: {value}")
        return value

    def booting(self) -> contextlib.AbstractContextManager:
        return contextlib.nullcontext()

    def start_world(self) -> None:
        self._t0 = time.monotonic()
        self._call("start_world", self._t0)

    def world_time(self) -> float:
        return 0.0 if self._t0 is None else time.monotonic() - self._t0

    @property
    def results(self) -> list[dict]:
        return self._call("results")

    def passed(self, now: float) -> int:
        return self._call("passed", now)

    def inject(self, fault: str, *args: object) -> None:
        """One of the simulated drives' fault injections (SimulatedDrives.<fault>), in the twin's process."""
        self._call("inject", fault, args)

    def frame(self, timeout: float) -> Frame:
        h, w = self._shape
        with self._lock:  # the next frame is not rendered into the buffer while this one is copied out
            seq, stamp = self._ask(("frame", timeout), timeout + 5.0)
            buf = np.ndarray((h * w * 5,), np.uint8, self._shm.buf)
            rgb = buf[: h * w * 3].reshape(h, w, 3).copy()
            depth = buf[h * w * 3:].view(np.uint16).reshape(h, w).copy()
            del buf
        return Frame(rgb, depth, stamp, seq)

    def close(self) -> None:
        """The twin's process ended (asked, then killed), the wire, the pipe and the shared memory released;
        idempotent."""
        if self._closed:
            return
        self._closed = True
        atexit.unregister(self.close)
        child.end(self._proc, lambda: self._call("close", timeout=5.0))
        if hasattr(self, "bus"):
            self.bus.shutdown()
        if hasattr(self, "_conn"):
            self._conn.close()
        self._shm.close()
        with contextlib.suppress(FileNotFoundError):
            self._shm.unlink()


class RemoteCamera:
    """The twin process's camera as a FrameSource in the cell's process."""

    def __init__(self, plant: TwinProcess) -> None:
        self.plant = plant
        self.camera: CameraInfo = truth.CAMERA
        self.failed: str | None = None  # an injected camera fault (tests, fault benches)

    def read(self, timeout: float = 1.0) -> Frame | None:
        if self.failed:
            raise CameraError(self.failed)
        try:
            frame = self.plant.frame(timeout)
        except (TimeoutError, RuntimeError, OSError, EOFError) as e:
            raise CameraError(f"the simulated camera: {e}") from None
        if self.failed:
            raise CameraError(self.failed)
        return frame

    def kept(self) -> float | None:
        return self.plant._call("kept")

    def close(self) -> None:
        pass  # the process's, closed with it


def _plant_main(cfg: CellConfig, sc: SimConfig, wire: socket.socket, conn, shm_name: str) -> None:
    """The twin's process: drives and world on their thread, the camera on request, until told to close."""
    import signal
    from multiprocessing import shared_memory

    # A stop is the cell's to make: it closes this process once the arm is at rest (systemd signals both).
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    # The renderer must not hold the drives' thread off for the default 5 ms, nor, preempted by other processes
    # while it holds this process's GIL, for longer: it runs at real-time priority below the drives'. It
    # renders only when the cell asks for a frame (about a fifth of a core here), far from the kernel's
    # real-time throttling.
    control = twin_control(cfg, True)
    sys.setswitchinterval(control.gil_switch_interval)
    realtime(max(1, drive_priority(control) - 10), "sim camera")
    shm = shared_memory.SharedMemory(name=shm_name)
    plant = TwinPlant(cfg, sc, threaded=True, wire=wire)
    h, w = truth.CAMERA.height, truth.CAMERA.width
    frame_buf = [np.ndarray((h * w * 5,), np.uint8, shm.buf)]  # let go before the shared memory closes
    conn.send(("ready",))

    def handle(request: tuple) -> object:
        what = request[0]
        if what == "start_world":
            return plant.world_clock.start(request[1])
        if what == "frame":
            f = plant.source.read(request[1])
            buf = frame_buf[0]
            buf[: h * w * 3] = f.rgb.reshape(-1)
            buf[h * w * 3:].view(np.uint16)[:] = f.depth.reshape(-1)
            return f.seq, f.stamp
        if what == "results":
            return list(plant.results)
        if what == "passed":
            return plant.passed(request[1])
        if what == "kept":
            return plant.source.kept()
        if what == "inject":
            return getattr(plant.drives, request[1])(*request[2])
        raise ValueError(f"unknown request {what!r}")

    try:
        child.serve(conn, handle)
    finally:
        plant.close()
        frame_buf.clear()
        shm.close()
