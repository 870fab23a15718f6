"""python -m app bench stream: the control loop streaming setpoints to the simulated drives, timed.

The real master and control loop play the cell's standard move (planner "pso") forth and back on simulated
CiA 402 drives on python-can's virtual bus, all in this process. With --with-perception the detector runs
beside them in a thread on 640×512 frames, one after the other as fast as it goes ("perception":
"detector"; where app.perception.detector cannot be built, a convolution stack of yolov5s's size,
"torch-load"). The simulated drives run in this process too, so they take their share of the GIL and of
the two cores; on the line they are hardware.

Keys: rate_hz (cycles over the time between the first and last cycle start), period_p50_ms / period_p99_ms
(time between successive cycle starts), jitter_p99_ms (|period − nominal|), missed_deadlines (cycles whose
frames were not all sent within control.deadline of their scheduled start, plus slots skipped),
bus_load_pct (every frame the master sent or received, 47 + 8·dlc·1.2 bits each, over the bitrate),
with_perception, perception, perception_fps, late_p99_ms (cycle start after its scheduled time),
work_p99_ms (a cycle's own work), cycles, seconds, sync_source, realtime_priority (SCHED_FIFO of the
control thread and the simulated drives' thread, 0 = none), gil_switch_interval_ms, torch_threads,
load_average_1min (of the whole machine: other processes share these cores), faults (how many faults
of each kind latched during the run: each is reset and the streaming goes on from where the arm stopped).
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
from app.control.loop import ControlError, Mode
from app.control.settings import ControlSettings
from app.kinematics.model import ArmModel
from app.planning import moves, planner
from app.sim.drives import control_on_sim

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
    except Exception as e:  # another engineer's module, mid-change: fall back to the same load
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


def main(argv: list[str], config_path: str | None = None) -> int:
    p = argparse.ArgumentParser(prog="app bench stream")
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--with-perception", action="store_true")
    p.add_argument("--realtime", type=int, default=None, metavar="PRIO",
                   help="SCHED_FIFO priority of the control and simulation threads (default: the configuration's)")
    p.add_argument("--torch-threads", type=int, default=1)
    args = p.parse_args(argv)
    if args.seconds <= 0:
        p.error("--seconds must be positive")
    cfg = config.load(config_path)
    settings = ControlSettings.from_config(cfg)
    if args.realtime is not None:
        settings = dataclasses.replace(settings, realtime_priority=args.realtime)
    logging.getLogger("canopen").setLevel(logging.WARNING)
    model = ArmModel.from_config(cfg)
    w = moves.standard_move(cfg, model)
    forth, back = planner.plan(model, w, "pso").trajectory, planner.plan(model, w[::-1], "pso").trajectory

    perception, kind = None, None
    if args.with_perception:
        import torch

        torch.set_num_threads(args.torch_threads)
        kind, infer = _perception()
        perception = Perception(infer)
        perception.start()
        time.sleep(2.0)  # past the first forwards (allocations, caches), as perception is up before the arm

    rig = control_on_sim(settings, w[0])
    loop, master = rig.loop, rig.master
    try:
        loop.enable()  # a fault while enabling is reset like any other below
        first, missed0 = loop.timing.count, loop.timing.missed
        master.reset_load()
        t0, frames0 = time.perf_counter(), perception.done if perception else 0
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
            loop.wait_for(lambda st: st.mode is not Mode.HOLDING, 1.0)
        elapsed = time.perf_counter() - t0
        bits, count, missed = master.bits, loop.timing.count, loop.timing.missed
        fps = ((perception.done - frames0) / elapsed) if perception else None
    finally:
        if perception is not None:
            perception.stop.set()
            perception.join(10.0)
        rig.close()
    due, start, end = loop.timing.window(first, count)
    out = {**timing_stats(due, start, end, settings.period),
           "missed_deadlines": missed - missed0,
           "bus_load_pct": round(100.0 * bits / (settings.bus.bitrate * elapsed), 2),
           "with_perception": args.with_perception, "perception": kind,
           "perception_fps": round(fps, 2) if fps is not None else None,
           "cycles": count - first, "seconds": round(elapsed, 2), "sync_source": settings.bus.sync_source,
           "realtime_priority": settings.realtime_priority,
           "gil_switch_interval_ms": sys.getswitchinterval() * 1e3,
           "torch_threads": args.torch_threads if args.with_perception else None,
           "load_average_1min": os.getloadavg()[0], "faults": dict(Counter(faults))}
    print(json.dumps(out))
    return 0
