"""The LeTMC-520 RGB-D camera as a FrameSource.

Inside is an Orbbec Astra Pro: colour comes over UVC (V4L2, OpenCV's backend), depth over OpenNI2 (the
`openni` bindings over the vendor's libOpenNI2.so). The two streams are not synchronised and their clocks
differ, so each stream is grabbed on its own thread, every depth frame's device time is mapped to the host's
monotonic clock, and each colour frame is paired with the depth frame nearest in time (within `max_skew`;
else the frame goes out without depth, counted, and the localiser falls back on the belt plane). Depth is
registered to colour in software: every depth pixel back-projected with the depth intrinsics, moved by the
depth → colour extrinsic and projected into the colour camera, the nearest surface winning.

A camera that is not there fails `open` with what is missing and what to check; one that stops delivering
makes `read` raise CameraError after its timeout. Neither ever blocks the caller longer.
"""

from __future__ import annotations

import collections
import functools
import math
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from app import calibration
from app.calibration import CameraInfo
from app.config import CellConfig, ConfigError
from app.perception.frame import Frame
from app.perception.source import CameraError

DEFAULT_REGISTRATION = calibration.CALIB_DIR / "depth.yaml"


@dataclass(frozen=True)
class CameraSettings:
    colour_device: str = "/dev/video0"
    fps: float = 10.0
    openni2_dir: str = "/usr/lib/OpenNI2"  # where libOpenNI2.so and its OpenNI2/Drivers folder lie
    depth_uri: str = ""  # "" = the first OpenNI2 device
    depth_width: int = 640
    depth_height: int = 480
    depth_fps: int = 30
    max_skew: float = 0.02  # s: colour and depth further apart than this are not paired
    stall: float = 1.0  # s: a stream silent this long is a camera fault

    @classmethod
    def from_config(cls, cfg: CellConfig) -> CameraSettings:
        r = cfg.section("camera")
        s = cls(colour_device=r.string("colour_device"), fps=r.number("fps", positive=True),
                openni2_dir=r.string("openni2_dir"), depth_uri=r.string("depth_uri"),
                depth_width=r.integer("depth_width"), depth_height=r.integer("depth_height"),
                depth_fps=r.integer("depth_fps"), max_skew=r.number("max_skew", positive=True),
                stall=r.number("stall", positive=True))
        if s.max_skew >= 1.0 / s.fps:
            raise ConfigError(cfg.path, "camera.max_skew", f"below one colour frame period ({1 / s.fps:.3f} s)",
                              s.max_skew)
        return s


class Stream(Protocol):
    """One of the camera's two streams: `grab` blocks at most `timeout` s and gives (host stamp, image) or None."""

    def grab(self, timeout: float) -> tuple[float, np.ndarray] | None: ...

    def close(self) -> None: ...


class ClockMap:
    """Device time → host monotonic time. The offset is the smallest (arrival − device time) seen over a
    recent window: the frame that travelled fastest shows the clocks' difference best, and a window lets a
    slow drift between the two crystals through."""

    def __init__(self, window: int = 300) -> None:
        self._offsets: collections.deque[float] = collections.deque(maxlen=window)

    def __call__(self, device_s: float, arrival_s: float) -> float:
        self._offsets.append(arrival_s - device_s)
        return device_s + min(self._offsets)


@dataclass(frozen=True)
class Registration:
    """Depth camera intrinsics and T_colour_depth (depth-camera points → colour-camera points)."""

    depth: CameraInfo
    T_colour_depth: np.ndarray

    @functools.cached_property
    def rays(self) -> np.ndarray:
        """Normalised image coordinates (x/z, y/z) of every depth pixel, (h, w, 2): computed once."""
        v, u = np.mgrid[0 : self.depth.height, 0 : self.depth.width]
        xy = self.depth.undistort(np.column_stack([u.ravel(), v.ravel()]).astype(np.float64))
        return xy.reshape(self.depth.height, self.depth.width, 2)

    @classmethod
    def load(cls, path: Path | str = DEFAULT_REGISTRATION) -> Registration:
        """One file: the depth camera's camera_info, and translation + rotation of T_colour_depth."""
        return cls(calibration.load_camera(path), calibration.load_handeye(path).T_base_camera)


def register_depth(depth_mm: np.ndarray, reg: Registration, colour: CameraInfo) -> np.ndarray:
    """Depth (mm, 0 = none) of the depth camera → depth (mm) along the colour camera's optical axis at every
    colour pixel. Each depth pixel covers the colour pixels its footprint spans (the colour image is finer),
    and where two surfaces land on one pixel the nearer one wins."""
    if depth_mm.shape != (reg.depth.height, reg.depth.width):
        raise CameraError(f"depth frame is {depth_mm.shape[1]}×{depth_mm.shape[0]}, its calibration is for "
                          f"{reg.depth.width}×{reg.depth.height} (camera.depth_width/height)")
    v, u = np.nonzero(depth_mm)
    z = depth_mm[v, u].astype(np.float64) / 1000.0
    xy = reg.rays[v, u]
    pts = np.column_stack([xy * z[:, None], z])
    pc = pts @ reg.T_colour_depth[:3, :3].T + reg.T_colour_depth[:3, 3]
    ok = pc[:, 2] > 0
    pc = pc[ok]
    px = colour.project(pc)
    zc = pc[:, 2]
    out = np.zeros((colour.height, colour.width), np.uint16)
    # A depth pixel spans fx_colour / fx_depth colour pixels at any distance.
    side = max(1, math.ceil(colour.K[0, 0] / reg.depth.K[0, 0] - 1e-9))
    # Far first, near last: numpy keeps the last write to a pixel, so the nearest surface wins.
    order = np.argsort(-zc, kind="stable")
    u0 = np.floor(px[order, 0] - (side - 1) / 2).astype(np.int64)
    v0 = np.floor(px[order, 1] - (side - 1) / 2).astype(np.int64)
    zmm = np.clip(np.round(zc[order] * 1000.0), 1, 65535).astype(np.uint16)
    for du in range(side):
        for dv in range(side):
            uu, vv = u0 + du, v0 + dv
            inside = (uu >= 0) & (uu < colour.width) & (vv >= 0) & (vv < colour.height)
            out[vv[inside], uu[inside]] = zmm[inside]
    return out


class _Grabber(threading.Thread):
    """Runs one stream's blocking grab on its own thread, keeping the latest few frames."""

    def __init__(self, name: str, stream: Stream, keep: int) -> None:
        super().__init__(name=f"camera-{name}", daemon=True)
        self.stream = stream
        self.frames: collections.deque[tuple[float, np.ndarray]] = collections.deque(maxlen=keep)
        self.cond = threading.Condition()
        self.error: str | None = None
        self.last = time.monotonic()
        self._halt = threading.Event()

    def run(self) -> None:
        while not self._halt.is_set():
            try:
                got = self.stream.grab(0.2)
            except Exception as e:  # a driver error ends the stream; read() reports it
                with self.cond:
                    self.error = f"{type(e).__name__}: {e}"
                    self.cond.notify_all()
                return
            if got is not None:
                with self.cond:
                    self.frames.append(got)
                    self.last = time.monotonic()
                    self.cond.notify_all()

    def stop(self) -> None:
        self._halt.set()


class LeTMC520:
    """Paired, registered RGB-D frames from the camera's two streams."""

    def __init__(self, colour: Stream, depth: Stream, camera: CameraInfo, registration: Registration,
                 settings: CameraSettings) -> None:
        self.camera, self.registration, self.settings = camera, registration, settings
        self._colour = _Grabber("colour", colour, keep=2)
        self._depth = _Grabber("depth", depth, keep=8)
        self._colour.start()
        self._depth.start()
        self._seq = 0
        self.unpaired = 0  # colour frames that went out without depth
        self._closed = False

    @classmethod
    def open(cls, settings: CameraSettings, camera: CameraInfo, registration: Registration) -> LeTMC520:
        colour = V4L2Colour.open(settings, camera)
        try:
            depth = OpenNI2Depth.open(settings)
        except CameraError:
            colour.close()
            raise
        return cls(colour, depth, camera, registration, settings)

    def read(self, timeout: float = 1.0) -> Frame | None:
        s = self.settings
        g = self._colour
        with g.cond:
            if not g.cond.wait_for(lambda: g.frames or g.error, timeout):
                raise CameraError(f"LeTMC-520 colour ({s.colour_device}): no frame for {timeout:.1f} s — "
                                  "check the USB cable and that no other program holds the camera")
            if g.error:
                raise CameraError(f"LeTMC-520 colour ({s.colour_device}) stopped: {g.error}")
            stamp, rgb = g.frames.popleft()
        depth = self._pair(stamp)
        if depth is None:
            self.unpaired += 1
            registered = np.zeros(rgb.shape[:2], np.uint16)
        else:
            registered = register_depth(depth, self.registration, self.camera)
        self._seq += 1
        return Frame(rgb=rgb, depth=registered, stamp=stamp, seq=self._seq)

    def _pair(self, stamp: float) -> np.ndarray | None:
        """The depth frame nearest to `stamp`: waits (at most max_skew) for one at or after it, so the
        nearest is known, then takes the closest within max_skew."""
        s, g = self.settings, self._depth
        with g.cond:
            g.cond.wait_for(lambda: g.error or any(t >= stamp for t, _ in g.frames), s.max_skew)
            if g.error:
                raise CameraError(f"LeTMC-520 depth (OpenNI2) stopped: {g.error}")
            if time.monotonic() - g.last > s.stall:
                raise CameraError(f"LeTMC-520 depth (OpenNI2): no frame for {s.stall:.1f} s — check the camera's "
                                  "USB connection")
            if not g.frames:
                return None
            t, d = min(g.frames, key=lambda f: abs(f[0] - stamp))
        return d if abs(t - stamp) <= s.max_skew else None

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for g in (self._colour, self._depth):
            g.stop()
        for g in (self._colour, self._depth):
            g.join(timeout=1.0)
            g.stream.close()


class V4L2Colour:
    """The colour stream over V4L2 (UVC). The driver's buffer timestamps are CLOCK_MONOTONIC, the host's
    clock; where the driver gives none, the time of the grab stands in."""

    def __init__(self, cap, camera: CameraInfo) -> None:
        self.cap, self.camera = cap, camera

    @classmethod
    def open(cls, settings: CameraSettings, camera: CameraInfo) -> V4L2Colour:
        import cv2

        dev = settings.colour_device
        if dev.startswith("/dev/") and not os.path.exists(dev):
            raise CameraError(f"LeTMC-520 colour: no device {dev} — is the camera plugged in? "
                              "(`v4l2-ctl --list-devices` lists what is there)")
        cap = cv2.VideoCapture(dev, cv2.CAP_V4L2)
        if not cap.isOpened():
            raise CameraError(f"LeTMC-520 colour: {dev} does not open as a V4L2 camera (is the service's user "
                              "in the video group, and no other program using it?)")
        cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*"MJPG"))
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, camera.width)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, camera.height)
        cap.set(cv2.CAP_PROP_FPS, settings.fps)
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # the newest frame, not a queue of old ones
        w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        if (w, h) != (camera.width, camera.height):
            cap.release()
            raise CameraError(f"LeTMC-520 colour: {dev} gives {w}×{h}, the intrinsics are for "
                              f"{camera.width}×{camera.height} (calibrate at the size the camera gives)")
        return cls(cap, camera)

    def grab(self, timeout: float) -> tuple[float, np.ndarray] | None:
        import cv2

        ok, bgr = self.cap.read()
        now = time.monotonic()
        if not ok:
            time.sleep(min(timeout, 0.05))
            return None
        ms = self.cap.get(cv2.CAP_PROP_POS_MSEC)
        stamp = ms / 1000.0 if 0 < ms / 1000.0 <= now else now
        return stamp, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def close(self) -> None:
        self.cap.release()


class OpenNI2Depth:
    """The depth stream over OpenNI2, 1 mm units, its device clock mapped to the host's."""

    def __init__(self, device, stream, openni2) -> None:
        self.device, self.stream, self._ni = device, stream, openni2
        self._clock = ClockMap()

    @classmethod
    def open(cls, settings: CameraSettings) -> OpenNI2Depth:
        try:
            from openni import openni2
        except ImportError:
            raise CameraError("LeTMC-520 depth: the `openni` Python package is not installed "
                              "(pip install openni)") from None
        try:
            openni2.initialize(settings.openni2_dir)
        except Exception as e:
            raise CameraError(f"LeTMC-520 depth: OpenNI2 does not load from {settings.openni2_dir} "
                              f"({str(e).splitlines()[0]}); install the camera's OpenNI2 SDK there or set "
                              "camera.openni2_dir") from None
        try:
            dev = openni2.Device(settings.depth_uri) if settings.depth_uri else openni2.Device.open_any()
            stream = dev.create_depth_stream()
            stream.set_video_mode(openni2.c_api.OniVideoMode(
                pixelFormat=openni2.c_api.OniPixelFormat.ONI_PIXEL_FORMAT_DEPTH_1_MM,
                resolutionX=settings.depth_width, resolutionY=settings.depth_height, fps=settings.depth_fps))
            stream.start()
        except Exception as e:
            raise CameraError(f"LeTMC-520 depth: no OpenNI2 depth device ({str(e).splitlines()[0]}) — is the "
                              "camera plugged in and the udev rule for it installed?") from None
        return cls(dev, stream, openni2)

    def grab(self, timeout: float) -> tuple[float, np.ndarray] | None:
        if self._ni.wait_for_any_stream([self.stream], timeout) is None:
            return None
        f = self.stream.read_frame()
        arrival = time.monotonic()
        img = np.frombuffer(f.get_buffer_as_uint16(), dtype=np.uint16).reshape(f.height, f.width).copy()
        return self._clock(f.timestamp / 1e6, arrival), img

    def close(self) -> None:
        self.stream.stop()
        self.device.close()
