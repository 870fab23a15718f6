"""python -m app bench panel: what a viewer of the panel's live camera costs the perception thread.

The perception thread's work per frame (app.perception.pipeline.Pipeline.process: the detector, the localiser,
the tap) is timed on rendered twin frames, in blocks that alternate between no panel at all and a panel with a
viewer connected over HTTP to its MJPEG stream (the view drawing and encoding on its own thread, the server
sending on its own), so that drift of a shared machine falls on both alike.

Keys: frame_ms_without, frame_ms_with (medians over all frames of their blocks), ratio (with / without;
target ≤ 1.05), viewer_frames (JPEGs the viewer received), frames, blocks, camera_fps.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time

import numpy as np

from app import calibration, config
from app.perception import pipeline
from app.perception.pipeline import Pipeline
from app.sim import render, truth
from app.sim.world import World, WorldConfig


def _frames(cfg: config.CellConfig, n: int, seed: int) -> list:
    world = World(cfg, WorldConfig(belt_speed=cfg.belt.speed, feed_x=-0.40), np.random.default_rng(seed))
    world.set_belt(0.0, True)
    world.prefill(0.40)
    world.feed(10_000)
    rend = render.Renderer(truth.CAMERA, truth.T_BASE_CAMERA, cfg.belt.height, seed=seed)
    rng = np.random.default_rng(seed + 1)
    out = []
    for k in range(n):
        t = k / 10.0
        world.advance(t)
        out.append(rend.render(world.truth(), rng, stamp=t, seq=k, belt_offset=cfg.belt.speed * t)[0])
    return out


VIEWER = """
import sys, urllib.request
n = 0
with urllib.request.urlopen(sys.argv[1], timeout=10) as r:
    while chunk := r.read1(65536):
        n += chunk.count(b"\\xff\\xd9")
        print(n, flush=True)
"""


class _Viewer:
    """A browser's share of the work, stood in for by a process of its own (as a browser is) that reads the
    MJPEG stream and counts the JPEGs."""

    def __init__(self, url: str) -> None:
        self.proc = subprocess.Popen([sys.executable, "-c", VIEWER, url], stdout=subprocess.PIPE, text=True)

    def close(self) -> int:
        self.proc.terminate()
        out, _ = self.proc.communicate(15)
        lines = out.split()
        return int(lines[-1]) if lines else 0


def main(argv: list[str], config_path: str | None = None) -> int:
    p = argparse.ArgumentParser(prog="app bench panel")
    p.add_argument("--frames", type=int, default=20, help="frames per block (≥ 5)")
    p.add_argument("--blocks", type=int, default=6, help="blocks of each kind, alternating (≥ 2)")
    p.add_argument("--weights", default=None)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    if args.frames < 5 or args.blocks < 2:
        p.error("--frames ≥ 5 and --blocks ≥ 2")
    from app.panel.camera import CameraView, projector
    from app.panel.server import PanelServer
    from app.panel.settings import PanelSettings
    from app.usage import open_detector

    cfg = config.load(config_path)
    cam = calibration.load_camera()
    T = calibration.load_handeye().T_base_camera
    frames = _frames(cfg, args.frames, args.seed)
    det = open_detector(args.weights)
    pipe = Pipeline(det, pipeline.localizer(cfg, cam, T, det))
    for f in frames[:3]:  # warm-up
        pipe.process(f)
    settings = PanelSettings(port=0)
    view = CameraView(settings.camera_fps, projector(cam, T))
    status = {"ok": True, "status": {"state": "running"}}
    server = PanelServer(lambda req: status, settings, view)
    server.start()
    times: dict[bool, list[float]] = {False: [], True: []}
    jpegs = 0
    try:
        for b in range(2 * args.blocks):
            watched = b % 2 == 1
            viewer = None
            if watched:
                pipe.tap = view.offer
                viewer = _Viewer(server.url + "api/camera.mjpg")
                end = time.monotonic() + 10
                while view.viewers == 0 and time.monotonic() < end:
                    time.sleep(0.01)
            for f in frames:
                t0 = time.perf_counter()
                pipe.process(f)
                times[watched].append(time.perf_counter() - t0)
                time.sleep(max(0.0, 0.1 - (time.perf_counter() - t0)))  # the camera's 10 frames a second
            if viewer is not None:
                jpegs += viewer.close()
                pipe.tap = None
                end = time.monotonic() + 10
                while view.viewers and time.monotonic() < end:
                    time.sleep(0.01)
    finally:
        server.close()
    without, with_ = (1e3 * statistics.median(times[k]) for k in (False, True))
    print(json.dumps({"frame_ms_without": round(without, 2), "frame_ms_with": round(with_, 2),
                      "ratio": round(with_ / without, 3), "viewer_frames": jpegs, "frames": len(frames),
                      "blocks": args.blocks, "camera_fps": settings.camera_fps}))
    return 0
