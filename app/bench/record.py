"""python -m app bench record: what recording costs the perception thread.

Rendered frames (rendered beforehand: the renderer is the twin, not the cell) go through the perception
thread's work, the sink calls included: frame → detector → localiser → tracker, at the camera's rate.
Blocks of frames alternate between no recording and the MCAP recorder (writing to a temporary file), so
both see the same machine load. The control thread's joint samples (250 Hz) go to the recorder too,
outside the timed part. Keys: frame_ms_without, frame_ms_with (medians per frame), ratio (with /
without: the median, over neighbouring pairs of blocks, of the ratio of their medians), frames,
frames_dropped, colour, encode_ms (the recorder thread's colour encoding of one frame, median),
bytes_per_frame (of the file), detector_threads.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from app import calibration, config
from app.perception import pipeline
from app.record.recorder import Recorder, RecordingSettings
from app.record.sink import NullSink
from app.sim import render
from app.sim.world import World, WorldConfig


def main(argv: list[str], config_path: str | None = None) -> int:
    p = argparse.ArgumentParser(prog="app bench record")
    p.add_argument("--frames", type=int, default=40, help="per mode")
    p.add_argument("--block", type=int, default=5, help="frames per block before switching mode")
    p.add_argument("--rate", type=float, default=5.0, help="camera frame rate (Hz), the sim cell's")
    p.add_argument("--colour", choices=("png", "jpeg"), default="png")
    p.add_argument("--weights", default=None)
    p.add_argument("--detector-threads", type=int, default=None,
                   help="CPU threads of the detector (default: service.detector_threads, as the service runs it)")
    p.add_argument("--seed", type=int, default=1)
    args = p.parse_args(argv)
    from app.usage import open_detector

    cfg = config.load(config_path)
    threads = args.detector_threads
    if threads is None:
        r = cfg.section("service")
        threads = r.integer("detector_threads") if r.has("detector_threads") else 1
    import torch

    torch.set_num_threads(threads)  # the rest of the cores stay free for the control loop and the recorder
    det = open_detector(args.weights)
    cam = calibration.load_camera()
    T = calibration.load_handeye().T_base_camera
    world = World(cfg, WorldConfig(belt_speed=cfg.belt.speed, feed_x=-0.40), np.random.default_rng(args.seed))
    world.set_belt(0.0, True)  # a belt that runs throughout: no cell stops it here
    world.prefill(0.40)
    world.feed(1000)
    rend = render.Renderer(cam, T, cfg.belt.height, seed=args.seed)
    rng = np.random.default_rng(args.seed + 1)
    n = 2 * args.frames
    frames = []
    for k in range(n):
        t = k / args.rate
        world.advance(t)
        frames.append(rend.render(world.truth(), rng, stamp=t, seq=k, belt_offset=world.wc.belt_speed * t)[0])
    localizer = pipeline.localizer(cfg, cam, T)
    tracker = pipeline.tracker(cfg)
    tracker.belt.command(0.0, True)
    times: dict[bool, list[float]] = {False: [], True: []}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        rec = Recorder(path, camera=cam, T_base_camera=T, settings=RecordingSettings(colour=args.colour))
        null = NullSink()
        pipes = {rec: pipeline.Pipeline(det, localizer, rec), null: pipeline.Pipeline(det, localizer, null)}
        period = 1.0 / args.rate
        samples, q = int(round(period / 0.004)), np.zeros(6)
        next_t = time.monotonic()
        for k, frame in enumerate(frames):
            recording = (k // args.block) % 2 == 1
            sink = rec if recording else null
            next_t += period
            t0 = time.perf_counter()
            sink.frame(frame)
            got = pipes[sink].process(frame)  # as the perception thread does
            sink.tracks(frame.stamp, tracker.update(got.observations, frame.stamp))
            times[recording].append((time.perf_counter() - t0) * 1e3)
            # The control thread's samples of the same interval (250 Hz), for the recorder to write too.
            for j in range(samples):
                sink.joints(frame.stamp + j * 0.004, q, q)
            time.sleep(max(0.0, next_t - time.monotonic()))  # the camera's pace: the next frame is not yet there
        rec.close()
        size = path.stat().st_size
    enc = []
    for frame in frames[:10]:
        bgr = cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR)
        t0 = time.perf_counter()
        if args.colour == "png":
            cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, RecordingSettings().png_level])
        else:
            cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, RecordingSettings().jpeg_quality])
        enc.append((time.perf_counter() - t0) * 1e3)
    without, with_ = statistics.median(times[False]), statistics.median(times[True])
    # Each block with the recorder against the block without just before it: a machine whose load drifts
    # (other work starting, stopping) moves both alike.
    b = args.block
    pairs = [statistics.median(times[True][i:i + b]) / statistics.median(times[False][i:i + b])
             for i in range(0, min(len(times[True]), len(times[False])), b)]
    print(json.dumps({
        "frame_ms_without": without,
        "frame_ms_with": with_,
        "ratio": statistics.median(pairs),
        "frames": len(times[True]),
        "frames_dropped": rec.frames_dropped,
        "colour": args.colour, "detector_threads": threads,
        "encode_ms": statistics.median(enc),
        "bytes_per_frame": size / max(rec.frames_written, 1),
    }))
    return 0
