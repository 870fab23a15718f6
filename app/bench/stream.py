"""python -m app bench stream: the setpoint stream to simulated drives in their own process, timed where the
drives receive it, beside the work the cell does.

The real master and stream ([control] rt_core, or --rt-core: "c" the real-time core, "python" the Python
loop) play the cell's standard move (planner "pso") forth and back. The simulated CiA 402 drives and the I/O
node run in a process of their own, as a line's drives are hardware, on a socket pair carrying struct
can_frame; they timestamp every frame in the kernel (SO_TIMESTAMPNS) as it arrives. Beside the stream, in
the cell's process: --with-perception the detector on 640×512 frames back to back ("perception":
"detector"; where it cannot be built, a convolution stack of yolov5s's size, "torch-load"),
--with-planning the PSO planner and the collision check of its trajectory in a loop, --with-recording the
MCAP recorder encoding 1280×1024 frames at the camera's rate.

Keys kept from before: rate_hz, period_p50_ms / period_p99_ms / jitter_p99_ms / late_p99_ms / work_p99_ms
(of the stream's own cycle starts), missed_deadlines (cycles not done within control.deadline of their slot,
plus slots skipped), bus_load_pct, with_perception, perception, perception_fps, cycles, seconds,
sync_source, realtime_priority, gil_switch_interval_ms, torch_threads, load_average_1min, faults (how many
of each kind latched: each is reset and the streaming goes on from where the arm stopped).

Where the drives receive it: rt_core ("c" or "python"), rt_priority_granted (SCHED_FIFO of the stream's
thread), sync_source ("rt-core", "loop" or "periodic"), syncs, sync_interval_p50_ms, sync_interval_p99_dev_ms
(|interval − period|), sync_interval_min_ms, sync_interval_max_ms, missed_setpoints (SYNCs before which a
drive got no RPDO since the previous SYNC), with_planning, plans, with_recording, frames_recorded.
host_wake_p99_ms / host_wake_max_ms: how late a bare native thread at the same priority woke from 4 ms
sleeps over 5 s just before the run, under the same load: the floor this machine sets under any stream.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable

import numpy as np

from app import config
from app.control import rtcore
from app.control.clock import MonotonicClock
from app.control.loop import ControlError, Mode
from app.control.settings import ControlSettings
from app.control.stream import open_stream
from app.kinematics.model import ArmModel
from app.planning import moves, planner
from app.sim.drives import DrivesProcess

FRAME_HW = (512, 640)


def _detector() -> Callable[[np.ndarray], object]:
    import torch

    from app.perception.detector import Detector
    from models import processing, weights
    from models.runtime import TorchBackend
    from models.yolo import DetectionModel
    from models.yolov5s import CLASS_NAMES, yolov5s

    torch.manual_seed(0)
    model = DetectionModel(yolov5s(len(CLASS_NAMES))).eval()
    meta = weights.meta_of(model, CLASS_NAMES, processing.DEFAULT_INPUT_HW, "random")
    return Detector(TorchBackend(model, meta)).detect


def _torch_load() -> Callable[[np.ndarray], object]:
    """Convolutions of yolov5s's size (stride 32, ~8 GFLOPs at 640×512) on the frame."""
    import torch
    from torch import nn

    layers: list[nn.Module] = []
    c_in = 3
    for c_out, stride in ((32, 2), (64, 2), (64, 1), (128, 2), (128, 1), (256, 2), (256, 1), (512, 2), (512, 1)):
        layers += [nn.Conv2d(c_in, c_out, 3, stride, 1), nn.SiLU()]
        c_in = c_out
    net = nn.Sequential(*layers).eval()

    def run(frame: np.ndarray) -> object:
        with torch.inference_mode():
            x = torch.from_numpy(frame).permute(2, 0, 1)[None].float() / 255.0
            return net(x)
    return run


class Perception(threading.Thread):
    """Runs `infer` on frames back to back until stopped; counts them."""

    def __init__(self, infer: Callable[[np.ndarray], object]) -> None:
        super().__init__(name="perception", daemon=True)
        rng = np.random.default_rng(0)
        self.frames = [rng.integers(0, 256, (*FRAME_HW, 3), dtype=np.uint8) for _ in range(4)]
        self.infer = infer
        self.done = 0
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            self.infer(self.frames[self.done % len(self.frames)])
            self.done += 1


def _perception() -> tuple[str, Callable[[np.ndarray], object]]:
    try:
        return "detector", _detector()
    except (ImportError, OSError, ValueError) as e:  # no detector to load here: a torch load of its size instead
        print(f"app bench stream: detector unavailable ({e!r}); using a torch load of its size", file=sys.stderr)
        return "torch-load", _torch_load()


def timing_stats(due: np.ndarray, start: np.ndarray, end: np.ndarray, period: float) -> dict:
    periods = np.diff(start) / 1e6
    jitter = np.abs(periods - period * 1e3)
    return {
        "rate_hz": round((len(start) - 1) / ((start[-1] - start[0]) * 1e-9), 3),
        "period_p50_ms": round(float(np.percentile(periods, 50)), 4),
        "period_p99_ms": round(float(np.percentile(periods, 99)), 4),
        "jitter_p99_ms": round(float(np.percentile(jitter, 99)), 4),
        "late_p99_ms": round(float(np.percentile((start - due) / 1e6, 99)), 4),
        "work_p99_ms": round(float(np.percentile((end - start) / 1e6, 99)), 4),
    }


class Planning(threading.Thread):
    """The planner and the collision check of what it planned, back to back until stopped."""

    def __init__(self, cfg: config.CellConfig, model: ArmModel, w: np.ndarray) -> None:
        super().__init__(name="planning", daemon=True)
        from app.planning.collision import CellGeometry

        self.geometry = CellGeometry(cfg, model)
        self.model, self.w = model, w
        self.done = 0
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            plan = planner.plan(self.model, self.w if self.done % 2 == 0 else self.w[::-1], "pso")
            self.geometry.check(plan.trajectory)
            self.done += 1


class Recording(threading.Thread):
    """The MCAP recorder fed the camera's frames at its rate, encoding them on its own thread."""

    def __init__(self, cfg: config.CellConfig, folder: str) -> None:
        super().__init__(name="recording-feed", daemon=True)
        from app.perception.frame import Frame
        from app.record.recorder import Recorder, RecordingSettings
        from app.sim import truth

        cam = truth.CAMERA
        rng = np.random.default_rng(1)
        self.frames = [Frame(rng.integers(0, 256, (cam.height, cam.width, 3), dtype=np.uint8),
                             rng.integers(300, 900, (cam.height, cam.width), dtype=np.uint16), 0.0, k)
                       for k in range(2)]
        self.recorder = Recorder(os.path.join(folder, "bench.mcap"), camera=cam, T_base_camera=truth.T_BASE_CAMERA,
                                 settings=RecordingSettings.from_config(cfg))
        self.period = 1.0 / cfg.section("camera").number("fps", positive=True)
        self.stop = threading.Event()

    def run(self) -> None:
        import dataclasses as dc

        k = 0
        while not self.stop.wait(self.period):
            self.recorder.frame(dc.replace(self.frames[k % 2], stamp=time.monotonic(), seq=k))
            k += 1


def sync_stats(stamps: np.ndarray, period: float) -> dict:
    iv = np.diff(stamps) * 1e3
    if iv.size == 0:
        return {"syncs": int(stamps.size)}
    return {"syncs": int(stamps.size), "sync_interval_p50_ms": round(float(np.percentile(iv, 50)), 4),
            "sync_interval_p99_dev_ms": round(float(np.percentile(np.abs(iv - period * 1e3), 99)), 4),
            "sync_interval_min_ms": round(float(iv.min()), 4), "sync_interval_max_ms": round(float(iv.max()), 4)}


def main(argv: list[str], config_path: str | None = None) -> int:
    p = argparse.ArgumentParser(prog="app bench stream")
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--with-perception", action="store_true")
    p.add_argument("--with-planning", action="store_true")
    p.add_argument("--with-recording", action="store_true")
    p.add_argument("--rt-core", choices=("c", "python"), default=None,
                   help="the stream: the real-time core or the Python loop (default: [control] rt_core)")
    p.add_argument("--realtime", type=int, default=None, metavar="PRIO",
                   help="SCHED_FIFO priority of the stream's and the drives' threads (default: the configuration's)")
    p.add_argument("--torch-threads", type=int, default=1)
    args = p.parse_args(argv)
    if args.seconds <= 0:
        p.error("--seconds must be positive")
    cfg = config.load(config_path)
    settings = ControlSettings.from_config(cfg)
    if args.realtime is not None:
        settings = dataclasses.replace(settings, realtime_priority=args.realtime)
    if args.rt_core is not None:
        settings = dataclasses.replace(settings, rt_core=args.rt_core)
    logging.getLogger("canopen").setLevel(logging.WARNING)
    model = ArmModel.from_config(cfg)
    w = moves.standard_move(cfg, model)
    forth, back = planner.plan(model, w, "pso").trajectory, planner.plan(model, w[::-1], "pso").trajectory

    import tempfile

    workers: list[threading.Thread] = []
    perception, kind, planning, recording = None, None, None, None
    tmp = tempfile.TemporaryDirectory(prefix="bench-stream-")
    # The drives keep time as hardware would: real-time priority below the stream's, in their own process.
    drives = DrivesProcess(settings, w[0], realtime_priority=max(1, (settings.realtime_priority
                                                                    or rtcore.CORE_PRIORITY) - 10))
    bus = drives.bus
    loop = None
    try:
        if args.with_perception:
            import torch

            torch.set_num_threads(args.torch_threads)
            kind, infer = _perception()
            perception = Perception(infer)
            workers.append(perception)
        if args.with_planning:
            planning = Planning(cfg, model, w)
            workers.append(planning)
        if args.with_recording:
            recording = Recording(cfg, tmp.name)
            workers.append(recording)
        for t in workers:
            t.start()
        if workers:
            time.sleep(2.0)  # past the first forwards and plans (allocations, caches), as the cell is up before the arm
        host_late, host_fifo = None, None
        if rtcore.why_not() is None:
            host_late, host_fifo = rtcore.probe_wake(settings.period, round(5.0 / settings.period),
                                                     settings.realtime_priority or rtcore.CORE_PRIORITY)
        clock = MonotonicClock()
        master, loop = open_stream(settings, bus, clock)
        loop.start()
        loop.enable()  # a fault while enabling is reset like any other below
        first, missed0 = loop.timing.count, loop.timing.missed
        load = loop if isinstance(loop, rtcore.CoreLoop) else master
        load.reset_load()
        t0, wall0 = time.perf_counter(), time.time()
        frames0 = perception.done if perception else 0
        plans0 = planning.done if planning else 0
        k, faults, last = 0, [], None
        while time.perf_counter() - t0 < args.seconds:
            st = loop.wait_for(lambda st: st.mode in (Mode.HOLDING, Mode.FAULTED), 30.0)
            if st.fault is None:
                move = forth if k % 2 == 0 else back
            else:
                # Timing is what this measures: note the fault, reset, and go on from where the arm stopped.
                if st.fault is not last:
                    faults.append(st.fault.kind.value)
                    last = st.fault
                loop.reset()
                try:
                    loop.wait_for(lambda st: st.mode is not Mode.FAULTED, 1.0)
                    st = loop.wait_for(lambda st: st.mode in (Mode.HOLDING, Mode.FAULTED), 5.0)
                except TimeoutError:
                    continue
                if st.fault is not None:
                    continue  # latched again: counted at the next round
                # Back to the start along a joint-space line: planned through the move's via points from
                # anywhere, the 3-5-3 can overshoot J5's range (the guard refuses that as an invalid setpoint).
                move, k = planner.plan(model, np.linspace(st.q_command, w[0], 4), "pso").trajectory, 1
            try:
                loop.play(move)
            except ControlError:
                continue  # faulted since: the next round resets
            k += 1
            # Taken by the next cycle after play() returned (a move of no length is over in that cycle).
            c0 = loop.status.cycle
            loop.wait_for(lambda st, c0=c0: st.mode is not Mode.HOLDING or st.cycle > c0 + 1, 1.0)
        elapsed, wall1 = time.perf_counter() - t0, time.time()
        bits, count, missed = load.bits, loop.timing.count, loop.timing.missed
        fps = ((perception.done - frames0) / elapsed) if perception else None
        plans = (planning.done - plans0) if planning else None
        granted = getattr(getattr(loop, "core", None), "granted", None)
        due, start, end = loop.timing.window(first, count)
    finally:
        for t in workers:
            t.stop.set()
        for t in workers:
            t.join(10.0)
        recorded = None
        if recording is not None:
            recording.recorder.close()
            recorded = recording.recorder.frames_written
        if loop is not None:
            loop.close()
        stamps, missed_setpoints = drives.syncs()
        drives.close()
        tmp.cleanup()
    in_run = stamps[(stamps >= wall0) & (stamps <= wall1)]
    out = {"rt_core": loop.rt_core, "rt_priority_granted": granted,
           **timing_stats(due, start, end, settings.period),
           "missed_deadlines": missed - missed0,
           "bus_load_pct": round(100.0 * bits / (settings.bus.bitrate * elapsed), 2),
           "sync_source": "rt-core" if loop.rt_core == "c" else ("periodic" if loop.periodic_sync else "loop"),
           **sync_stats(in_run, settings.period), "missed_setpoints": missed_setpoints,
           "host_wake_p99_ms": round(float(np.percentile(host_late, 99)) * 1e3, 4) if host_late is not None else None,
           "host_wake_max_ms": round(float(host_late.max()) * 1e3, 4) if host_late is not None else None,
           "host_wake_fifo": host_fifo,
           "with_perception": args.with_perception, "perception": kind,
           "perception_fps": round(fps, 2) if fps is not None else None,
           "with_planning": args.with_planning, "plans": plans,
           "with_recording": args.with_recording, "frames_recorded": recorded,
           "cycles": count - first, "seconds": round(elapsed, 2),
           "realtime_priority": settings.realtime_priority,
           "gil_switch_interval_ms": sys.getswitchinterval() * 1e3,
           "torch_threads": args.torch_threads if args.with_perception else None,
           "load_average_1min": os.getloadavg()[0], "faults": dict(Counter(faults))}
    print(json.dumps(out))
    return 0
