"""The cell on its hardware: the LeTMC-520 (a FrameSource), the detector, localiser and tracker, the CiA 402
drives and the valve node on the configured CAN bus, and the real cycle, on the monotonic clock.

Threads: perception (read a frame, detect, localise; the results go through a queue), control (the
ControlLoop's own thread, the only writer to the bus) and the service's main thread, which feeds the
tracker and steps the cycle. The cell's clock is time.monotonic(): frame stamps are on it too.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import replace

import numpy as np

from app import calibration
from app.cell.cycle import Cycle, CycleConfig
from app.cell.traybook import TrayBook
from app.config import CellConfig
from app.control.clock import MonotonicClock
from app.control.loop import ControlLoop, Mode
from app.control.settings import ControlSettings
from app.control.valves import CanIoValves, GpioValves, ValveOutputs
from app.kinematics.model import ArmModel
from app.perception.letmc520 import LeTMC520, Registration
from app.perception.localize import Localizer, LocalizerConfig
from app.perception.source import CameraError, FrameSource
from app.perception.tracker import Tracker, TrackerConfig
from app.planning.collision import CellGeometry
from app.planning.trajectory import JointTrajectory
from app.record.sink import Sink, record_control
from app.service.settings import ServiceSettings

log = logging.getLogger("service")

READ_TIMEOUT = 1.0  # s without a frame before the camera counts as stopped
VALVE_FIELDS = {"gripper": "gripper_closed", "push": "cylinder_extended", "belt": "belt_running"}


class StartError(RuntimeError):
    """A part of the cell could not be started; the message names it and what to check."""


def open_camera(settings: ServiceSettings, camera: calibration.CameraInfo) -> FrameSource:
    """The LeTMC-520 as configured, its depth registered to colour with the registration file."""
    try:
        registration = Registration.load(settings.registration)
        return LeTMC520.open(settings.camera, camera, registration)
    except (CameraError, calibration.CalibrationError) as e:
        raise StartError(f"camera: {e}") from None


class LoopArm:
    """The cycle's Arm on a ControlLoop that runs on its own thread."""

    def __init__(self, loop: ControlLoop) -> None:
        self.loop = loop
        self._outputs = ValveOutputs()
        self._played_at: int | None = None  # the loop's cycle when a play() was queued, until it shows

    def play(self, traj: JointTrajectory) -> None:
        self._played_at = self.loop.status.cycle
        self.loop.play(traj)

    def busy(self) -> bool:
        st = self.loop.status
        if self._played_at is not None:
            # Queued commands are taken at the start of a cycle: two cycles on, it has been taken.
            if st.mode is Mode.MOVING or st.cycle >= self._played_at + 2:
                self._played_at = None
            else:
                return True
        return st.mode is Mode.MOVING

    def joints(self) -> np.ndarray:
        return self.loop.status.q_command.copy()

    def set_valve(self, name: str, on: bool) -> None:
        self._outputs = replace(self._outputs, **{VALVE_FIELDS[name]: on})
        self.loop.set_valves(self._outputs)

    def gripper_closed_empty(self) -> bool | None:
        return self.loop.status.inputs.gripper_closed

    def fault(self) -> str | None:
        f = self.loop.status.fault
        return None if f is None else str(f)


class Perception:
    """Frames → detections → world observations, on its own thread; the main thread takes the results."""

    def __init__(self, source: FrameSource, detector, localizer: Localizer, sink: Sink) -> None:
        self.source, self.detector, self.localizer, self.sink = source, detector, localizer, sink
        self.results: queue.Queue = queue.Queue(maxsize=8)
        self.error: str | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="perception", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                frame = self.source.read(READ_TIMEOUT)
                if frame is None:
                    raise CameraError("the camera ended its stream")
                self.sink.frame(frame)
                dets = self.detector.detect(frame.rgb)
                obs = self.localizer.observe(dets, frame.depth, frame.stamp)
                self.sink.detections(frame.stamp, frame.seq, dets)
                self.sink.observations(frame.stamp, obs)
                try:
                    self.results.put_nowait((frame.stamp, obs))
                except queue.Full:  # the cell thread is behind: the oldest is the least useful
                    self.results.get_nowait()
                    self.results.put_nowait((frame.stamp, obs))
        except Exception as e:
            self.error = f"perception: {e}"
            log.error("%s", self.error)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(READ_TIMEOUT + 1.0)
        self.source.close()


class HardwareCell:
    """The cell the service steps on real hardware (a ServedCell)."""

    def __init__(self, cfg: CellConfig, settings: ServiceSettings, source: FrameSource, detector,
                 sink: Sink) -> None:
        from app.control.master import BootError, Master, open_bus

        self.sink = sink
        control = ControlSettings.from_config(cfg)
        self.period = control.period
        he = calibration.load_handeye(settings.handeye)
        bus_s = control.bus
        try:
            self.bus = open_bus(bus_s)
        except Exception as e:  # python-can raises OSError, CanError or ValueError by interface
            raise StartError(f"CAN: cannot open {bus_s.interface} {bus_s.channel}: {e} "
                             "(is the interface up? systemctl status cuttage-can0)") from None
        self.valves = None
        try:
            master = Master(self.bus, control, MonotonicClock())
            try:
                master.boot()
            except BootError as e:
                raise StartError(f"CAN: {e}") from None
            if control.valves.backend == "canopen":
                self.valves = CanIoValves(master, control.valves.io, round(control.valves.refresh * 1e9))
            else:
                self.valves = GpioValves(control.valves.io)
            self.loop = ControlLoop(control, master, self.valves, master.clock)
            self.loop.start()
            self.loop.enable()
            try:
                self.loop.wait_for(lambda st: st.mode is Mode.HOLDING, control.enable_timeout + 1.0)
            except TimeoutError as e:
                raise StartError(f"drives: {e}") from None
        except BaseException:
            self._close_bus()
            raise
        log.info("drives enabled and holding")
        model = ArmModel.from_config(cfg)
        self.tracker = Tracker(TrackerConfig(belt_speed_prior=cfg.belt.speed))
        localizer = Localizer(source.camera, he.T_base_camera, LocalizerConfig(cfg.belt.height))
        self.book = TrayBook.open(settings.data_dir / "traybook.json", cfg.tray.rows * cfg.tray.cols)
        self.cycle = Cycle(cfg, model, LoopArm(self.loop), self.tracker, self.book, CycleConfig.from_config(cfg),
                           sink=sink, geometry=CellGeometry(cfg, model, he.T_base_camera))
        self.cycle.model_period = self.period
        self.perception = Perception(source, detector, localizer, sink)
        self.perception.start()
        self._valves: dict[str, bool] = {}
        self._camera_fault = False
        self._last_cycle = -1
        self.t = time.monotonic()

    def healthy(self) -> bool:
        """The control thread is alive and has cycled since the last call (the notify thread's, every ≥ 0.25 s)."""
        cycle = self.loop.status.cycle
        ok = self.loop.died is None and cycle != self._last_cycle
        self._last_cycle = cycle
        return ok

    def step(self) -> None:
        now = time.monotonic()
        if self.perception.error and not self._camera_fault:
            self._camera_fault = True
            self.loop.request_stop(self.perception.error)  # blind: the arm must not go on
        while True:
            try:
                stamp, obs = self.perception.results.get_nowait()
            except queue.Empty:
                break
            self.sink.tracks(stamp, self.tracker.update(obs, stamp))
        self._valves = record_control(self.sink, now, self.loop.status, self._valves)
        self.cycle.step(now)
        self.t = now + self.period

    def _close_bus(self) -> None:
        if isinstance(self.valves, GpioValves):
            self.valves.close()
        self.bus.shutdown()

    def close(self) -> None:
        try:
            self.perception.close()
        finally:
            self.loop.close()
            self._close_bus()
