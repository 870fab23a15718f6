"""The LeTMC-520 frame source: colour and depth paired by time, depth registered to colour, and a camera
that is missing or falls silent reported, never waited on for ever."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from app import calibration
from app.calibration import CameraInfo
from app.perception import letmc520
from app.perception.letmc520 import CameraSettings, ClockMap, LeTMC520, Registration, register_depth
from app.perception.source import CameraError

COLOUR = CameraInfo(320, 256, np.array([[275.0, 0, 159.5], [0, 275.0, 127.5], [0, 0, 1]]), np.zeros(5))
DEPTH = CameraInfo(160, 120, np.array([[144.0, 0, 79.5], [0, 144.0, 59.5], [0, 0, 1]]), np.zeros(5))


def _reg(dx: float = 0.025) -> Registration:
    T = np.eye(4)
    T[0, 3] = dx
    return Registration(DEPTH, T)


class Scripted:
    """A stream that gives its frames as fast as asked, then falls silent."""

    def __init__(self, frames: list[tuple[float, np.ndarray]]) -> None:
        self.frames = list(frames)
        self.closed = False

    def grab(self, timeout: float):
        if self.frames:
            return self.frames.pop(0)
        time.sleep(timeout)
        return None

    def close(self) -> None:
        self.closed = True


def _depth(value: int) -> np.ndarray:
    return np.full((DEPTH.height, DEPTH.width), value, np.uint16)


def _wait(cond, limit: float = 2.0) -> None:
    end = time.monotonic() + limit
    while not cond() and time.monotonic() < end:
        time.sleep(0.005)


def _camera(colour_stamps, depth_frames, **kw) -> LeTMC520:
    now = time.monotonic()
    rgb = np.zeros((COLOUR.height, COLOUR.width, 3), np.uint8)
    colour = Scripted([(now + t, rgb) for t in colour_stamps])
    depth = Scripted([(now + t, d) for t, d in depth_frames])
    cam = LeTMC520(colour, depth, COLOUR, _reg(), CameraSettings(**kw))
    _wait(lambda: len(cam._depth.frames) == min(len(depth_frames), 8))
    cam.t0 = now
    return cam


def test_colour_is_paired_with_the_nearest_depth_frame() -> None:
    cam = _camera([0.0], [(-0.030, _depth(700)), (-0.012, _depth(650)), (0.004, _depth(600)),
                          (0.037, _depth(550))])
    try:
        f = cam.read(timeout=1.0)
        valid = f.depth[f.depth > 0]
        assert valid.size > 0.5 * f.depth.size
        assert abs(float(np.median(valid)) - 600) <= 1  # the 4 ms one, not the 12 ms one before
        assert f.stamp == pytest.approx(cam.t0)
        assert cam.unpaired == 0
    finally:
        cam.close()


def test_a_frame_with_no_depth_near_it_goes_out_without_depth_and_is_counted() -> None:
    cam = _camera([0.0], [(-0.080, _depth(600)), (0.060, _depth(600))], max_skew=0.02)
    try:
        f = cam.read(timeout=1.0)
        assert not f.depth.any()
        assert cam.unpaired == 1
    finally:
        cam.close()


def test_a_silent_colour_stream_raises_within_the_timeout() -> None:
    cam = _camera([], [(0.0, _depth(600))])
    try:
        done = threading.Event()
        with pytest.raises(CameraError, match="no frame for 0.3 s"):
            try:
                cam.read(timeout=0.3)
            finally:
                done.set()
        assert done.is_set()
    finally:
        cam.close()


def test_a_depth_stream_that_stopped_is_a_camera_fault() -> None:
    cam = _camera([0.0, 0.1, 0.2], [(0.0, _depth(600))], stall=0.2)
    try:
        cam.read(timeout=1.0)
        time.sleep(0.3)
        with pytest.raises(CameraError, match="depth"):
            cam.read(timeout=1.0)
    finally:
        cam.close()


def test_registration_moves_depth_into_the_colour_camera_and_the_nearer_surface_wins() -> None:
    d = _depth(600)
    d[50:70, 70:90] = 500  # a raised part in the middle of the depth image
    out = register_depth(d, _reg(0.025), COLOUR)
    # The belt plane at 600 mm (the cameras are side by side: the same depth along both optical axes).
    assert np.median(out[out > 0]) == 600
    # Where the raised part lands in colour: its centre pixel seen from the depth camera, moved 25 mm.
    p_depth = np.array([(80 - 79.5) / 144.0 * 0.5, (60 - 59.5) / 144.0 * 0.5, 0.5])
    u, v = COLOUR.project((p_depth + [0.025, 0, 0])[None])[0]
    assert out[int(round(v)), int(round(u))] == 500
    # The colour image is finer than the depth image: no holes inside the depth camera's view, away from the
    # raised part (whose parallax shadow is a true hole: the depth camera does not see there).
    assert (out[40:90, 60:260] > 0).all() and (out[170:200, 60:260] > 0).all()


def test_registration_refuses_a_depth_frame_of_another_size() -> None:
    with pytest.raises(CameraError, match="160×120"):
        register_depth(np.zeros((480, 640), np.uint16), _reg(), COLOUR)


def test_clock_map_takes_the_fastest_frame_as_the_offset() -> None:
    m = ClockMap(window=10)
    assert m(1.000, 101.020) == pytest.approx(101.020)
    assert m(1.100, 101.105) == pytest.approx(101.105)  # a faster frame: offset 100.005
    assert m(1.200, 101.240) == pytest.approx(101.205)  # a slow one keeps the best offset


def test_a_missing_camera_fails_at_open_with_what_to_check(tmp_path) -> None:
    s = CameraSettings(colour_device=str(tmp_path / "video9").replace(str(tmp_path), "/dev/nonexistent"))
    with pytest.raises(CameraError, match="no device /dev/nonexistent"):
        LeTMC520.open(s, COLOUR, _reg())


def test_missing_openni2_fails_with_where_it_looked(tmp_path) -> None:
    with pytest.raises(CameraError, match="OpenNI2|openni"):
        letmc520.OpenNI2Depth.open(CameraSettings(openni2_dir=str(tmp_path)))


def test_shipped_depth_registration_and_camera_settings_load() -> None:
    from app import config

    reg = Registration.load()
    assert (reg.depth.width, reg.depth.height) == (640, 480)
    s = CameraSettings.from_config(config.load())
    assert s.max_skew < 1 / s.fps
    cam = calibration.load_camera()
    out = register_depth(np.full((480, 640), 600, np.uint16), reg, cam)
    assert (out[400:600, 500:800] == 600).all()
