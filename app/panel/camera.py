"""The panel's live view. The perception thread only offers each frame with what the detector found (a
reference stored, nothing copied, drawn or encoded there); a thread of the view's own draws the detections,
the tracks and the next target on the newest frame and encodes it as JPEG at the panel's rate, and only
while someone watches: with no viewer it sleeps."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Any

import numpy as np

log = logging.getLogger("panel")

WIDTH = 640  # px of the view sent: the panel shows it at about this size
PETIOLE, STEM_END = (255, 200, 0), (0, 170, 255)  # BGR
TRACK, TARGET = (80, 220, 80), (40, 40, 255)


def projector(camera: Any, T_base_camera: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """Base-frame points (N, 3) → the colour camera's pixels (N, 2): `camera` its intrinsics
    (app.calibration.CameraInfo), T_base_camera the hand–eye calibration."""
    T_camera_base = np.linalg.inv(T_base_camera)
    return lambda points: camera.project(points @ T_camera_base[:3, :3].T + T_camera_base[:3, 3])


def attach(cell: Any, camera: Any, fps: float, overlay: Callable[[], dict[str, Any]]) -> CameraView:
    """A view tapped off the assembled cell's pipeline (app.cell.assembly.Cell), the tracks drawn through its
    calibration: `camera` the colour camera's intrinsics (app.calibration.CameraInfo)."""
    view = CameraView(fps, projector(camera, cell.calib.T_base_camera), overlay)
    cell.pipeline.tap = view.offer
    view.detach = lambda: setattr(cell.pipeline, "tap", None)
    return view


class CameraView:
    def __init__(self, fps: float, to_pixels: Callable[[np.ndarray], np.ndarray] | None = None,
                 overlay: Callable[[], dict[str, Any]] | None = None) -> None:
        """to_pixels: base-frame points (N, 3) → pixels (N, 2) of the colour camera; overlay: the tracks and the
        target as the cell's status has them (`tracks`, `target_track`)."""
        self.period = 1.0 / fps
        self.to_pixels, self.overlay = to_pixels, overlay
        self._latest: tuple[Any, Any] | None = None
        self._viewers = 0
        self._jpeg: tuple[int, bytes] | None = None
        self._wake = threading.Condition()
        self._closed = False
        self.encoded = 0
        self.detach: Callable[[], None] = lambda: None  # undoes attach()
        self._thread = threading.Thread(target=self._run, name="panel-camera", daemon=True)
        self._thread.start()

    # ---- the perception thread ----
    def offer(self, frame: Any, perceived: Any) -> None:
        self._latest = (frame, perceived)

    # ---- the server's ----
    def watch(self) -> None:
        with self._wake:
            self._viewers += 1
            self._wake.notify_all()

    def unwatch(self) -> None:
        with self._wake:
            self._viewers = max(0, self._viewers - 1)

    @property
    def viewers(self) -> int:
        return self._viewers

    def latest(self) -> tuple[int, bytes] | None:
        """(sequence number of the frame, JPEG) of the newest encoded view, or None before the first."""
        return self._jpeg

    def close(self) -> None:
        self.detach()
        with self._wake:
            self._closed = True
            self._wake.notify_all()
        self._thread.join(2.0)

    # ---- its own thread ----
    def _run(self) -> None:
        last_seq = None
        while True:
            with self._wake:
                while not self._closed and self._viewers == 0:
                    self._wake.wait()
                if self._closed:
                    return
                self._wake.wait(self.period)  # the panel's rate, whatever the camera's
                if self._closed:
                    return
            got = self._latest
            if got is None or got[0].seq == last_seq:
                continue
            frame, perceived = got
            last_seq = frame.seq
            try:
                self._jpeg = (frame.seq, self.draw(frame, perceived))
                self.encoded += 1
            except Exception:  # noqa: BLE001 - a view that cannot be drawn must not end the view
                log.exception("panel: the camera view could not be drawn")

    def draw(self, frame: Any, perceived: Any) -> bytes:
        import cv2

        h, w = frame.rgb.shape[:2]
        s = WIDTH / w
        img = cv2.resize(frame.rgb, (WIDTH, round(h * s)), interpolation=cv2.INTER_AREA)
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
        for d in getattr(perceived, "detections", []) or []:
            x1, y1, x2, y2 = (int(round(v * s)) for v in d.box)
            cv2.rectangle(img, (x1, y1), (x2, y2), PETIOLE if d.cls == 0 else STEM_END, 2)
            cv2.putText(img, f"{d.conf:.2f}", (x1, max(10, y1 - 3)), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                        PETIOLE if d.cls == 0 else STEM_END, 1, cv2.LINE_AA)
        snap = self.overlay() if self.overlay else {}
        tracks = snap.get("tracks") or []
        if tracks and self.to_pixels is not None:
            pts = self.to_pixels(np.array([[t["x"], t["y"], t["z"]] for t in tracks], dtype=float)) * s
            target = snap.get("target_track")
            for t, (u, v) in zip(tracks, pts, strict=True):
                if not (np.isfinite(u) and np.isfinite(v)):
                    continue
                c = (int(round(u)), int(round(v)))
                if t["id"] == target:
                    cv2.circle(img, c, 14, TARGET, 3)
                cv2.circle(img, c, 5, TRACK, -1 if t["confirmed"] else 1)
                cv2.putText(img, str(t["id"]), (c[0] + 7, c[1] - 7), cv2.FONT_HERSHEY_SIMPLEX, 0.45, TRACK, 1,
                            cv2.LINE_AA)
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 75])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        return buf.tobytes()
