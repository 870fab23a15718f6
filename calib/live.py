"""Taking views and samples from a running camera and arm.

- `take_views`: the camera's stream with the detections; a view is taken when the board has been still
  for a few frames and stands somewhere new (the technician moves it, holds it, moves it on).
- `take_samples`: the arm moves the board through a pose set; at each pose, once it has settled, one
  frame and the joints as the drives report them.
The camera is any FrameSource (the colour stream of a UVC camera here, the twin's renderer in the sim);
the arm anything with move_to / joints (the cell's control stack here, FK on the twin's joints in the sim).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from app.calibration import CameraInfo
from app.config import CellConfig
from app.perception.frame import Frame
from app.perception.source import CameraError, FrameSource
from calib.board import Board, Detection
from calib.handeye import write_samples_file
from calib.intrinsics import CalibrationFailed

STILL_PX = 0.6  # RMS corner motion between frames below which the board counts as still
STILL_FRAMES = 4
NOVEL = 0.06  # of the image width: how far a new view's corners must be from every view taken


class Arm(Protocol):
    def move_to(self, q: np.ndarray) -> None:
        """Move to joints q (rad) and return once the arm is at rest there."""

    def joints(self) -> np.ndarray:
        """The joints as the drives report them (rad)."""


class Preview:
    """The camera with the detections, in a window where there is a display; silent where there is not."""

    def __init__(self, title: str) -> None:
        self.title, self.on = title, True

    def show(self, grey: np.ndarray, det: Detection | None, text: str) -> None:
        if not self.on:
            return
        img = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)
        if det is not None:
            for p in det.pixels:
                cv2.circle(img, (int(p[0]), int(p[1])), 4, (0, 255, 0), 1)
        cv2.putText(img, text, (10, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (0, 200, 255), 2)
        try:
            cv2.imshow(self.title, img)
            cv2.waitKey(1)
        except cv2.error:
            self.on = False
            sys.stderr.write("no display here: the preview is off, progress follows on stderr\n")


def grey_of(frame: Frame) -> np.ndarray:
    return cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2GRAY)


def _rms_between(a: Detection, b: Detection) -> float:
    common, ia, ib = np.intersect1d(a.ids, b.ids, return_indices=True)
    if len(common) < 4:
        return float("inf")
    return float(np.sqrt(np.mean(np.sum((a.pixels[ia] - b.pixels[ib]) ** 2, axis=1))))


def take_views(source: FrameSource, board: Board, n: int, folder: Path, timeout: float = 600.0) -> list[Path]:
    """n still, distinct views of the board saved as PNG into folder; CalibrationFailed when the time runs out."""
    folder.mkdir(parents=True, exist_ok=True)
    preview = Preview("calib intrinsics")
    taken: list[Detection] = []
    paths: list[Path] = []
    last: Detection | None = None
    still = 0
    end = time.monotonic() + timeout
    while len(taken) < n:
        if time.monotonic() > end:
            raise CalibrationFailed(f"{len(taken)} of {n} views in {timeout:.0f} s: hold the whole board still "
                                    "in front of the camera, then move it somewhere new")
        frame = source.read(timeout=2.0)
        if frame is None:
            raise CalibrationFailed(f"the camera stream ended after {len(taken)} of {n} views")
        grey = grey_of(frame)
        det = board.detect(grey)
        still = still + 1 if det is not None and last is not None and _rms_between(det, last) < STILL_PX else 0
        last = det
        novel = det is not None and all(_rms_between(det, t) > NOVEL * grey.shape[1] for t in taken)
        if still >= STILL_FRAMES and novel:
            path = folder / f"view{len(taken):03d}.png"
            cv2.imwrite(str(path), grey)
            taken.append(det)
            paths.append(path)
            sys.stderr.write(f"view {len(taken)}/{n} taken ({len(det.ids)} corners)\n")
            still = 0
        state = "no board" if det is None else "hold still" if still < STILL_FRAMES else "move it somewhere new"
        preview.show(grey, det, f"{len(taken)}/{n}: {state}")
    return paths


def take_samples(arm: Arm, source: FrameSource, qs: list[np.ndarray], folder: Path, board: Board,
                 settle: float = 0.5) -> None:
    """Move through qs, one image and joint reading at each, into folder (PNG + samples.yaml)."""
    folder.mkdir(parents=True, exist_ok=True)
    entries = []
    for i, q in enumerate(qs):
        arm.move_to(q)
        time.sleep(settle)
        frame = source.read(timeout=2.0)
        if frame is None:
            raise CalibrationFailed(f"the camera stream ended at sample {i + 1} of {len(qs)}")
        name = f"sample{i:03d}.png"
        cv2.imwrite(str(folder / name), grey_of(frame))
        entries.append((name, arm.joints()))
        write_samples_file(folder, board, entries)  # after each: an interrupted run keeps what it took
        sys.stderr.write(f"\rsample {i + 1}/{len(qs)}")
    sys.stderr.write("\n")


class UvcCamera:
    """The colour stream of a UVC camera (the LeTMC-520's colour sensor) as a FrameSource; no depth."""

    def __init__(self, device: int, camera: CameraInfo) -> None:
        self.camera = camera
        self._cap = cv2.VideoCapture(device)
        if not self._cap.isOpened():
            raise CameraError(f"no camera at video device {device}: check the cable and /dev/video{device}")
        self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, camera.width)
        self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, camera.height)
        self._seq = 0

    def read(self, timeout: float = 1.0) -> Frame | None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            ok, bgr = self._cap.read()
            if ok:
                if (bgr.shape[1], bgr.shape[0]) != (self.camera.width, self.camera.height):
                    raise CameraError(f"the camera gives {bgr.shape[1]}x{bgr.shape[0]} px, expected "
                                      f"{self.camera.width}x{self.camera.height}")
                self._seq += 1
                rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                return Frame(rgb, np.zeros(rgb.shape[:2], np.uint16), time.monotonic(), self._seq)
        raise CameraError(f"no frame from the camera in {timeout} s")

    def close(self) -> None:
        self._cap.release()


class ControlArm:
    """The arm through the cell's control stack: CiA 402 master, supervised loop, jerk-limited moves."""

    def __init__(self, cfg: CellConfig) -> None:
        from app.control.clock import MonotonicClock
        from app.control.loop import ControlLoop
        from app.control.master import Master, open_bus
        from app.control.settings import ControlSettings
        from app.control.valves import CanIoValves, GpioValves
        from app.kinematics.model import ArmModel

        self.model = ArmModel.from_config(cfg)
        settings = ControlSettings.from_config(cfg)
        clock = MonotonicClock()
        try:
            master = Master(open_bus(settings.bus), settings, clock)
            master.boot()
        except Exception as e:  # python-can, canopen and the boot each raise their own
            raise CalibrationFailed(f"the arm's drives did not come up: {e}") from None
        valves = (CanIoValves(master, settings.valves.io, round(settings.valves.refresh * 1e9))
                  if settings.valves.backend == "canopen" else GpioValves(settings.valves.io))
        self.loop = ControlLoop(settings, master, valves, clock)
        self.loop.start()
        self.loop.enable()
        self.loop.wait_for(lambda s: s.mode.value == "holding", 5.0)

    def move_to(self, q: np.ndarray) -> None:
        from app.planning import planner

        start = self.loop.status.q_command.copy()
        if np.allclose(q, start, atol=1e-6):
            return
        w = np.array([start + (q - start) * f for f in (0.0, 1 / 3, 2 / 3, 1.0)])
        traj = planner.plan(self.model, w, "ruckig").trajectory
        self.loop.play(traj)
        self.loop.wait_for(lambda s: s.mode.value == "moving" or s.fault is not None, 2.0)
        st = self.loop.wait_for(lambda s: s.mode.value != "moving", traj.duration + 5.0)
        if st.fault is not None:
            raise CalibrationFailed(f"the arm stopped: {st.fault}")

    def joints(self) -> np.ndarray:
        return self.loop.status.q_actual.copy()

    def close(self) -> None:
        self.loop.close()
