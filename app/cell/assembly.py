"""The cell, assembled once, from parts: a frame source, a CAN bus, a clock, a sink, a data folder, the
detector and the calibration the cell computes with.

The line supplies the LeTMC-520 and SocketCAN (app.service.hardware); the twin supplies its camera, its
drives and I/O node on a virtual wire, and its world (app.sim.plant). Whatever the parts, the cell is the
same: the CiA 402 master and the supervised control loop on the bus, the valves, the one arm adapter, the
perception pipeline, the tracker, the tray book and the cycle. Two schedulers run it (app.cell.schedule):
threads in real time, or lockstep on a simulated clock.

Opening boots and configures the drives; `close()` undoes what was opened, in reverse order, and a failure
while opening does the same before it raises: no bus left open, no drive left enabled.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable
from contextlib import AbstractContextManager, ExitStack
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from app.calibration import CameraInfo
from app.cell.arm import LoopArm
from app.cell.cycle import Arm, Cycle, Tracks
from app.cell.traybook import TrayBook
from app.cell.values import CycleConfig
from app.config import CellConfig
from app.control.clock import Clock
from app.control.settings import ControlSettings
from app.control.valves import GpioValves
from app.errors import CellError
from app.kinematics.model import ArmModel
from app.perception import pipeline
from app.perception.pipeline import Perceived, Pipeline
from app.perception.source import FrameSource
from app.planning.collision import CellGeometry
from app.record.sink import NullSink, Sink, record_control

log = logging.getLogger("cell")


class StartError(CellError, RuntimeError):
    """A part of the cell could not be started; the message names it and what to check."""


@dataclass
class Parts:
    """What a plant hands the assembly. `booting` is held while the master boots (the twin in lockstep pumps
    its drives meanwhile); `close` releases what the plant opened (the bus among it), after the cell is
    closed; `control`, where set, the limits the plant needs instead of [control]'s."""

    source: FrameSource
    bus: object  # a python-can bus
    clock: Clock
    booting: Callable[[], AbstractContextManager] = contextlib.nullcontext
    close: Callable[[], None] = lambda: None
    control: ControlSettings | None = None  # the plant's own limits where it needs others than [control]


@dataclass(frozen=True)
class Calibration:
    """What the cell computes with: the colour camera's intrinsics and the camera in the base frame."""

    camera: CameraInfo
    T_base_camera: np.ndarray = field(repr=False)


def make_cycle(cfg: CellConfig, model: ArmModel, arm: Arm | None, tracks: Tracks, book: TrayBook | None,
               T_base_camera: np.ndarray, sink: Sink | None = None, period: float | None = None) -> Cycle:
    """The cycle as the cell runs it: the configured motion, the cell's geometry with the camera's mount where
    the calibration puts it, stepped at the control period. Replay asks the same one to choose."""
    control_period = period if period is not None else ControlSettings.from_config(cfg).period
    return Cycle(cfg, model, arm, tracks, book, CycleConfig.from_config(cfg), sink=sink or NullSink(),
                 geometry=CellGeometry(cfg, model, T_base_camera), model_period=control_period)


class Cell:
    """The assembled cell. The scheduler owns time: it starts the loop (a thread, or a step per period),
    hands the perception results to `observe` and calls `step(now)` once a control period."""

    def __init__(self, cfg: CellConfig, parts: Parts, detector, calib: Calibration, data_dir: Path,
                 sink: Sink | None = None) -> None:
        from app.control.loop import ControlError
        from app.control.master import BootError
        from app.control.stream import open_stream

        self.cfg, self.parts, self.calib = cfg, parts, calib
        self.sink = sink or NullSink()
        self.control = control = parts.control or ControlSettings.from_config(cfg)
        self.period = control.period
        self.model = ArmModel.from_config(cfg)
        self._stack = ExitStack()
        try:
            try:
                self.master, self.loop = open_stream(control, parts.bus, parts.clock, parts.booting)
            except BootError as e:
                raise StartError(f"CAN: {e}") from None
            except ControlError as e:
                raise StartError(f"control: {e}") from None
            valves = getattr(self.loop, "valves", None)
            if isinstance(valves, GpioValves):
                self._stack.callback(valves.close)
            # Closing the loop disables the drives and ends its thread, before the valves and the bus go.
            self._stack.callback(self.loop.close)
            self.arm = LoopArm(self.loop)
            self.tracker = pipeline.tracker(cfg)
            self.pipeline = Pipeline(detector, pipeline.localizer(cfg, calib.camera, calib.T_base_camera, detector),
                                     self.sink)
            data_dir.mkdir(parents=True, exist_ok=True)
            self.book = TrayBook.open(data_dir / "traybook.json", cfg.tray.rows * cfg.tray.cols)
            self.cycle = make_cycle(cfg, self.model, self.arm, self.tracker, self.book, calib.T_base_camera,
                                    self.sink, self.period)
        except BaseException:
            self._stack.close()
            raise
        self._valves: dict[str, bool] = {}

    def observe(self, got: Perceived) -> None:
        """A frame's observations into the tracker (the cell's thread only)."""
        tracks = self.tracker.update(got.observations, got.stamp)
        self.sink.tracks(got.stamp, tracks)
        self.cycle.grade(tracks)

    def step(self, now: float) -> None:
        """The cell's part of a control period: the loop's status recorded, one step of the cycle."""
        self._valves = record_control(self.sink, now, self.loop.status, self._valves)
        self.cycle.step(now)

    def close(self) -> None:
        """The drives disabled and the loop ended, then the valves; idempotent. The plant's parts (the bus, the
        camera) are the plant's to close."""
        self._stack.close()
