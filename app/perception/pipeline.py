"""Frame → detections → world observations: the one perception chain of the cell, the benches and replay.

`Pipeline.process` is a pure step over a frame (the detector, the localiser, what it publishes); the tracker
is fed by whoever owns the cell's time (the cell's thread in real time, the lockstep scheduler in the twin),
so its state is touched by one thread only. `PerceptionThread` runs the pipeline over a frame source on its
own thread, as the cell does in real time: results go through a bounded queue, newest kept.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass

import numpy as np

from app.calibration import CameraInfo
from app.config import CellConfig
from app.perception.belt import BeltTimeline
from app.perception.frame import Frame
from app.perception.localize import CuttingObservation, Localizer, LocalizerConfig
from app.perception.source import CameraError, FrameSource
from app.perception.tracker import Tracker, TrackerConfig
from app.record.sink import NullSink, Sink

log = logging.getLogger("perception")

READ_TIMEOUT = 1.0  # s without a frame before the camera counts as stopped


def localizer(cfg: CellConfig, camera: CameraInfo, T_base_camera: np.ndarray, detector: object = None) -> Localizer:
    """The localiser as the cell configures it: the calibrated camera and the belt plane, and the height its
    detector's petiole pixels look at (a detector that answers with the labels' own points, none)."""
    sight = float(getattr(detector, "petiole_sight", 0.0))
    return Localizer(camera, T_base_camera, LocalizerConfig(cfg.belt.height, petiole_sight=sight))


def tracker(cfg: CellConfig) -> Tracker:
    """The tracker as the cell configures it: the belt's speed as its velocity prior, the belt standing until
    the cell runs it (its timeline is the cycle's to command)."""
    return Tracker(TrackerConfig(belt_speed_prior=cfg.belt.speed), BeltTimeline(cfg.belt.ramp_s, running=False))


@dataclass(frozen=True)
class Perceived:
    """What one frame gave: its stamp and sequence number, the detections, the observations in the base
    frame, and the detector's and the whole chain's compute time (s)."""

    stamp: float
    seq: int
    detections: list
    observations: list[CuttingObservation]
    detect_s: float
    chain_s: float


class Pipeline:
    def __init__(self, detector, localizer: Localizer, sink: Sink | None = None) -> None:
        self.detector, self.localizer = detector, localizer
        self.sink = sink or NullSink()
        # Where set, handed each frame and its result (the panel's live view: it stores a reference, no more).
        self.tap = None

    def process(self, frame: Frame) -> Perceived:
        t0 = time.perf_counter()
        dets = self.detector.detect(frame.rgb)
        t1 = time.perf_counter()
        obs = self.localizer.observe(dets, frame.depth, frame.stamp, frame.rgb)
        t2 = time.perf_counter()
        self.sink.detections(frame.stamp, frame.seq, dets)
        self.sink.observations(frame.stamp, obs)
        got = Perceived(frame.stamp, frame.seq, dets, obs, t1 - t0, t2 - t0)
        if self.tap is not None:
            self.tap(frame, got)
        return got


class PerceptionThread:
    """Read a frame, record it, run the pipeline, hand on the result; until closed or the source fails (then
    `error` says why, and the cell must stop: it is blind)."""

    def __init__(self, source: FrameSource, pipeline: Pipeline, sink: Sink | None = None,
                 capacity: int = 8, boost: bool = False) -> None:
        """boost: a larger share of a busy CPU (app.control.loop.boost), where the control loop runs at
        real-time priority."""
        self.source, self.pipeline, self.boost = source, pipeline, boost
        self.sink = sink or NullSink()
        self.results: queue.Queue[Perceived] = queue.Queue(maxsize=capacity)
        self.error: str | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="perception", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        from app.control.loop import boost

        if self.boost:
            boost("perception")
        try:
            while not self._stop.is_set():
                frame = self.source.read(READ_TIMEOUT)
                if frame is None:
                    raise CameraError("the camera ended its stream")
                self.sink.frame(frame)
                got = self.pipeline.process(frame)
                try:
                    self.results.put_nowait(got)
                except queue.Full:  # the cell thread is behind: the oldest is the least useful
                    self.results.get_nowait()
                    self.results.put_nowait(got)
        except CameraError as e:  # the camera's own failure: its message says what to do
            if not self._stop.is_set():
                self.error = f"perception: {e}"
                log.error("%s", self.error)
        except Exception as e:  # anything else is a bug: the cell stops on it, the journal has its traceback
            if not self._stop.is_set():
                self.error = f"perception: {type(e).__name__}: {e}"
                log.exception("%s", self.error)

    def take(self) -> list[Perceived]:
        """Everything that came since the last call, oldest first."""
        out = []
        while True:
            try:
                out.append(self.results.get_nowait())
            except queue.Empty:
                return out

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(READ_TIMEOUT + 1.0)
        self.source.close()
