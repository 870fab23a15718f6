"""python -m app bench faults: every fault kind of the twin's catalogue (app.bench.catalogue) injected during a
motion of the real control loop on the simulated drives, and how the arm stopped.

By default in lockstep (--clock lockstep): simulated time, each control cycle followed by the drives' answer,
so the numbers are the loop's logic, the same every run; --clock real runs the control and simulation
threads in real time, where a busy machine adds missed deadlines of its own (--realtime PRIO: SCHED_FIFO).
--rt-core c|python picks the stream (default: [control] rt_core); "rt_core" says which ran.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging

from app import config
from app.bench.catalogue import KINDS, run_kind, within_targets
from app.bench.rig import control_on_sim
from app.control.loop import Mode
from app.control.settings import ControlSettings


def main(argv: list[str], config_path: str | None = None) -> int:
    p = argparse.ArgumentParser(prog="app bench faults")
    p.add_argument("--kinds", nargs="+", choices=list(KINDS), default=list(KINDS))
    p.add_argument("--clock", choices=("lockstep", "real"), default="lockstep",
                   help="lockstep: simulated time, one control cycle and the drives' answer after the other "
                        "(deterministic, blind to this machine's load); real: the control and simulation threads "
                        "in real time")
    p.add_argument("--realtime", type=int, default=None, metavar="PRIO",
                   help="SCHED_FIFO priority of the control and simulation threads (default: the configuration's)")
    p.add_argument("--rt-core", choices=("c", "python"), default=None,
                   help="the stream: the real-time core or the Python loop (default: [control] rt_core)")
    args = p.parse_args(argv)
    cfg = config.load(config_path)
    settings = ControlSettings.from_config(cfg)
    if args.realtime is not None:
        settings = dataclasses.replace(settings, realtime_priority=args.realtime)
    if args.rt_core is not None:
        settings = dataclasses.replace(settings, rt_core=args.rt_core)
    logging.getLogger("canopen").setLevel(logging.WARNING)
    rig = control_on_sim(settings, cfg.arm.home, lockstep=args.clock == "lockstep")
    try:
        rig.loop.enable()
        rig.wait_for(lambda st: st.mode is Mode.HOLDING, 2.0)
        results = {kind: run_kind(rig, kind, sign=1.0 if i % 2 == 0 else -1.0) for i, kind in enumerate(args.kinds)}
    finally:
        rig.close()
    print(json.dumps({"rt_core": rig.loop.rt_core, "period_ms": settings.period * 1e3, "clock": args.clock,
                      "realtime_priority": settings.realtime_priority, "faults": results,
                      "all_within_targets": all(within_targets(r) for r in results.values())}))
    return 0
