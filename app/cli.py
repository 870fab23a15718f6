"""The command line: one composition root that turns arguments into calls of the core."""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import logging
import math
import os
import sys
from collections.abc import Sequence

import numpy as np

from app import transforms
from app.errors import PlanningError
from app.files import OutputError, atomic, check_new_folder, check_writable, write_atomic
from app.usage import DEFAULT_WEIGHTS, OneLineParser, UsageError, load_config, open_detector

__all__ = ["DEFAULT_WEIGHTS", "UsageError", "build_parser", "main", "open_detector"]



def _finite(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"not a finite number: {text!r}")
    return v


def _model(args: argparse.Namespace):
    from app.kinematics.model import ArmModel

    try:
        return ArmModel.from_config(load_config(args.config))
    except ValueError as e:
        raise UsageError(str(e)) from None


def cmd_ik(args: argparse.Namespace) -> int:
    from app.kinematics import ik

    model = _model(args)
    pose = transforms.make([args.x, args.y, args.z], [args.rx, args.ry, args.rz])
    current = np.array(args.current) if args.current else model.home
    try:
        sols = ik.solve(model, pose, args.frame, ref=current)
    except ik.Unreachable as e:
        raise UsageError(f"unreachable: {e}") from None
    try:
        selected = ik.select(model, sols, current)
        problem = None
    except ik.OutOfLimits as e:
        selected, problem = None, str(e)
    if args.json:
        print(json.dumps({
            "solutions": [{"q": list(s.q), "within_limits": s.within_limits} for s in sols],
            "selected": list(selected.q) if selected else None,
        }))
    else:
        print(f"{'branch':>6} {'J1':>8} {'J2':>8} {'J3':>8} {'J4':>8} {'J5':>8} {'J6':>8}  (deg)")
        for s in sols:
            mark = "*" if selected is not None and s is selected else " " if s.within_limits else "x"
            print(f"{s.branch:>5}{mark} " + " ".join(f"{math.degrees(v):8.2f}" for v in s.q))
        print("* selected (nearest to the current joints), x outside the joint ranges")
    if problem:
        print(f"app ik: {problem}", file=sys.stderr)
        return 2
    return 0


def cmd_kin(args: argparse.Namespace) -> int:
    from app.kinematics import traversal, urdf

    model = _model(args)
    if args.kin_cmd == "urdf":
        text = urdf.urdf(model)
        if args.out:
            _writable(args.out, "app kin urdf: -o")
            write_atomic(args.out, text)
        else:
            sys.stdout.write(text)
        return 0
    cfg = load_config(args.config)
    targets = traversal.default_targets(cfg)
    rep = traversal.traverse(model, [p for _, p in targets])
    if args.json:
        print(json.dumps({
            "targets": rep.targets,
            "branch_mutation": {str(b): m for b, m in rep.branch_mutation.items()},
            "selection_mutation": rep.selection_mutation,
            "selection_branch_changes": rep.selection_branch_changes,
        }))
    else:
        print(traversal.format_report(rep))
    return 0 if rep.selection_mutation == 0 else 1


def _joints(text: str) -> list[float]:
    parts = text.split(",")
    if len(parts) != 6:
        raise argparse.ArgumentTypeError(f"expected 6 comma-separated joint angles (rad), got {len(parts)}")
    return [_finite(p) for p in parts]


MAX_RATE = 100_000.0  # Hz: --rate of plan's samples; a motion of seconds at this is megabytes, not gigabytes


def _writable(path: str, what: str) -> None:
    """UsageError (one line) unless an output can be written at path: checked before the work."""
    try:
        check_writable(path, what)
    except OutputError as e:
        raise UsageError(str(e)) from None


def cmd_plan(args: argparse.Namespace) -> int:
    from app.planning import planner, plot

    model = _model(args)
    if len(args.via) != 2:
        raise UsageError(f"app plan: expected exactly 2 --via points, got {len(args.via)}")
    if not 0 < args.rate <= MAX_RATE:
        raise UsageError(f"app plan: --rate must be in (0, {MAX_RATE:g}] Hz, got {args.rate:g}")
    for path, what in ((args.out, "--out"), (args.plot, "--plot")):
        if path:
            _writable(path, f"app plan: {what}")
    w = np.array([args.from_, *args.via, args.to])
    try:
        result = planner.plan(model, w, args.method)
    except PlanningError as e:
        raise UsageError(f"app plan: {e}") from None
    chk = planner.check(model, result.trajectory, w, rate=args.rate)
    if args.out:
        t, q, qd, qdd = result.trajectory.grid(args.rate)
        header = "t," + ",".join(f"q{i}" for i in range(1, 7)) + "," + ",".join(f"qd{i}" for i in range(1, 7)) \
            + "," + ",".join(f"qdd{i}" for i in range(1, 7))
        with atomic(args.out, "w") as f:
            np.savetxt(f, np.column_stack([t, q, qd, qdd]), delimiter=",", header=header, comments="", fmt="%.9g")
    if args.plot:
        histories = None
        if result.history is not None:
            histories = {result.method: result.history}
            other = "pso-basic" if args.method != "pso-basic" else "pso"
            histories[other] = planner.plan(model, w, other).history
        plot.save(args.plot, result.trajectory, model, histories)
    summary = {
        "method": result.method,
        "duration_s": result.duration,
        "segment_times_s": result.trajectory.segment_times,
        "compute_ms": result.compute_s * 1e3,
        "max_vel_ratio": chk.max_vel_ratio,
        "max_acc_ratio": chk.max_acc_ratio,
        "max_tcp_speed": chk.max_tcp_speed,
    }
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"{result.method}: {result.duration:.3f} s (segments "
              + ", ".join(f"{x:.3f}" for x in result.trajectory.segment_times)
              + f" s), computed in {result.compute_s * 1e3:.1f} ms")
        print(f"peaks: velocity {100 * chk.max_vel_ratio:.1f} %, acceleration {100 * chk.max_acc_ratio:.1f} % "
              f"of the limits; TCP {chk.max_tcp_speed:.3f} m/s (limit {model.max_tcp_speed} m/s)")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    try:
        mod = importlib.import_module(f"app.bench.{args.name}")
    except ModuleNotFoundError as e:
        if e.name != f"app.bench.{args.name}":
            raise
        raise UsageError(f"app bench: no benchmark named {args.name!r}") from None
    return mod.main(args.rest, config_path=args.config)


def _variety(args: argparse.Namespace):
    """The twin's cuttings as --leaf-rgb and --stem-scale ask: the paper's without them."""
    from app.sim.cuttings import Variety

    rgb = Variety.leaf_rgb
    if args.leaf_rgb:
        try:
            rgb = tuple(float(v) for v in args.leaf_rgb.split(","))
        except ValueError:
            raise UsageError(f"app {args.cmd}: --leaf-rgb: three numbers R,G,B, not {args.leaf_rgb!r}") from None
    try:
        return Variety(leaf_rgb=rgb, stem_scale=args.stem_scale)
    except ValueError as e:
        raise UsageError(f"app {args.cmd}: {e}") from None


def _variety_args(s: argparse.ArgumentParser) -> None:
    s.add_argument("--leaf-rgb", metavar="R,G,B", help="the twin's leaf colour (default the paper's 88,128,108)")
    s.add_argument("--stem-scale", type=_finite, default=1.0, metavar="K",
                   help="the twin's stem thickness, times the paper's (0.5–2)")


def cmd_sim(args: argparse.Namespace) -> int:
    from pathlib import Path

    from app.sim import dataset

    if args.n < 1:
        raise UsageError("app sim dataset: --n must be at least 1")
    variety = _variety(args)
    out = Path(args.out)
    try:
        check_new_folder(out, "--out")
    except OutputError as e:
        raise UsageError(f"app sim dataset: {e}") from None
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UsageError(f"app sim dataset: cannot make {out}: {e.strerror}") from None
    summary = dataset.write(out, args.n, args.seed, load_config(args.config), args.disordered,
                            variety=variety)
    print(json.dumps({"out": str(out), **summary}))
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from app.cell import report
    from app.record import commands as record_commands
    from app.sim import cell as sim_cell
    from calib.check import verify

    cfg = load_config(args.config)
    if args.cuttings < 1:
        raise UsageError("app run: --cuttings must be at least 1")
    from app import calibration
    from app.cell.assembly import Calibration
    from app.config import ConfigError
    from app.service import settings as service_settings

    try:  # the configuration's calibration files, as serve checks them
        svc = service_settings.from_config(cfg)
    except ConfigError as e:
        raise UsageError(str(e)) from None
    verdict = verify(svc.camera_calibration, svc.handeye)
    if not verdict.ok:
        raise UsageError(f"app run: calibration refused: {'; '.join(verdict.reasons)}")
    calib = Calibration(calibration.load_camera(svc.camera_calibration),
                        calibration.load_handeye(svc.handeye).T_base_camera)
    from app.cell.traybook import TrayBookError

    if args.report:  # before the run, not after it
        _writable(args.report, "app run: --report")
    variety = _variety(args)
    detector = open_detector(args.weights)
    if args.time_limit is not None and args.time_limit <= 0:
        raise UsageError("app run: --time-limit must be positive")
    sc = sim_cell.SimConfig(cuttings=args.cuttings, seed=args.seed, disordered=args.disordered, variety=variety,
                            **({"time_limit": args.time_limit} if args.time_limit is not None else {}))
    sink = _recording(lambda: record_commands.run_sink(cfg, args.record, args.weights or str(DEFAULT_WEIGHTS)))
    try:
        rep = sim_cell.run(cfg, detector, sc, Path(args.workdir), sink=sink, calib=calib)
    except (sim_cell.WorkdirTaken, TrayBookError) as e:  # a fault in a file or a folder: a person must look
        raise UsageError(f"app run: {e}") from None
    except OSError as e:  # a part of the machine (a full disk): the cell stopped safely first
        print(f"app run: the cell stopped: {e.strerror or e} ({e.filename or 'no file named'}); the arm is at "
              "rest and the valves are safe", file=sys.stderr)
        return 1
    finally:
        if sink is not None:
            sink.close()
    print(report.table(rep, "disordered" if args.disordered else "ordered"))
    if args.report:
        write_atomic(args.report, json.dumps(rep, indent=1))
    return 0


def _recording(call):
    """A recording command's call, its RecordingError as a usage error (one line, exit code 2)."""
    from app.record.reader import RecordingError

    try:
        return call()
    except RecordingError as e:
        raise UsageError(f"app: {e}") from None


def cmd_record(args: argparse.Namespace) -> int:
    from app.record import commands
    from app.record.export import ExportError

    try:
        if args.record_cmd == "export":
            return _recording(lambda: commands.export(args.files, args.out, args.select, args.labels, args.weights,
                                                      args.max))
        if args.record_cmd == "import-labels":
            return commands.import_labels(args.archive, args.into)
    except ExportError as e:
        raise UsageError(f"app record {args.record_cmd}: {e}") from None
    except OSError as e:
        where = f"{e.filename}: " if e.filename else ""
        raise UsageError(f"app record {args.record_cmd}: {where}{e.strerror or e}") from None
    return _recording(lambda: commands.info(args.file, args.json))


def cmd_replay(args: argparse.Namespace) -> int:
    from app.record import commands, reader

    _recording(lambda: reader.Recording.open(args.file))
    grading = None
    if args.judge_config:
        from app.cell.grading import GradingConfig

        grading = GradingConfig.from_config(load_config(args.judge_config))
    detector = open_detector(args.weights)
    return _recording(lambda: commands.replay(args.file, detector, args.weights or str(DEFAULT_WEIGHTS),
                                              args.report, args.fast, grading))


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="app", description="Carnation cuttings-sticking cell")
    p.add_argument("--config", help="cell configuration (TOML); default: the shipped app/cell.toml")
    p.add_argument("-v", "--verbose", action="store_true")
    sub = p.add_subparsers(dest="cmd", required=True, parser_class=OneLineParser)

    s = sub.add_parser("ik", help="closed-form IK of one pose (m, rad; R = Rz·Ry·Rx)")
    for name, unit in (("x", "m"), ("y", "m"), ("z", "m"), ("rx", "rad"), ("ry", "rad"), ("rz", "rad")):
        s.add_argument(name, type=_finite, metavar=name.upper(), help=f"the pose's {name.upper()} ({unit})")
    s.add_argument("--frame", choices=("tool", "flange"), default="tool")
    s.add_argument("--current", nargs=6, type=_finite, metavar="Q", help="current joints (rad)")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_ik)

    s = sub.add_parser("kin", help="kinematics tools")
    ks = s.add_subparsers(dest="kin_cmd", required=True, parser_class=OneLineParser)
    u = ks.add_parser("urdf", help="write the arm's URDF")
    u.add_argument("-o", "--out")
    t = ks.add_parser("traverse", help="mutation rate of each IK branch over the layout's targets")
    t.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_kin)

    s = sub.add_parser("plan", help="time-optimal joint trajectory through start, 2 via points and goal")
    s.add_argument("--from", dest="from_", type=_joints, required=True, metavar="Q")
    s.add_argument("--via", type=_joints, action="append", default=[], metavar="Q")
    s.add_argument("--to", type=_joints, required=True, metavar="Q")
    s.add_argument("--method", choices=("pso", "pso-printed", "pso-basic", "optimum", "ruckig", "topp", "conventional"),
                   default="pso")
    s.add_argument("--out", metavar="FILE.csv", help="samples t,q1..q6,qd1..qd6,qdd1..qdd6")
    s.add_argument("--rate", type=_finite, default=1000.0, metavar="HZ")
    s.add_argument("--plot", metavar="FILE.png")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_plan)

    s = sub.add_parser("bench", help="benchmarks: one JSON object on stdout")
    s.add_argument("name")
    s.add_argument("rest", nargs=argparse.REMAINDER)
    s.set_defaults(func=cmd_bench)

    s = sub.add_parser("sim", help="the digital twin's tools")
    ss = s.add_subparsers(dest="sim_cmd", required=True, parser_class=OneLineParser)
    d = ss.add_parser("dataset", help="render a YOLO-format data set of synthetic cuttings")
    d.add_argument("--out", required=True)
    d.add_argument("--n", type=int, required=True)
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--disordered", action="store_true", help="cuttings at any yaw, touching or overlapping")
    _variety_args(d)
    s.set_defaults(func=cmd_sim)

    s = sub.add_parser("run", help="run the cell (the simulated cell where no hardware is configured)")
    s.add_argument("--sim", action="store_true", help="the simulated cell (the default without hardware)")
    s.add_argument("--cuttings", type=int, default=32)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--disordered", action="store_true", help="cuttings at any yaw, touching or overlapping")
    s.add_argument("--report", metavar="FILE.json")
    s.add_argument("--weights", help=f"detector weights (default {DEFAULT_WEIGHTS})")
    s.add_argument("--workdir", default="out/sim", help="tray book and other state of the simulated cell")
    s.add_argument("--record", metavar="FILE.mcap", help="record to this file (default: [recording] directory)")
    s.add_argument("--time-limit", type=_finite, metavar="S",
                   help="simulated seconds at most (default 600; the run ends then, whatever was handled)")
    _variety_args(s)
    s.set_defaults(func=cmd_run)

    from app.service import commands as service_commands

    service_commands.register(sub)  # serve, ctl, config

    s = sub.add_parser("record", help="recordings (MCAP)")
    rs = s.add_subparsers(dest="record_cmd", required=True, parser_class=OneLineParser)
    i = rs.add_parser("info", help="topics, counts, time span, whether the file was closed cleanly")
    i.add_argument("file")
    i.add_argument("--json", action="store_true")
    e = rs.add_parser("export", help="frames to label: a YOLO data set, pre-labelled, and a CVAT archive")
    e.add_argument("files", nargs="+", metavar="FILE.mcap")
    e.add_argument("--out", required=True, metavar="DIR", help="a new folder for the data set")
    e.add_argument("--select", default="uncertain", metavar="all|uncertain|missed|every:N",
                   help="which frames (default uncertain; near-identical ones are dropped)")
    e.add_argument("--labels", choices=("detector", "truth"), default="detector",
                   help="starting labels: the detector's boxes, or the twin's truth (simulated cell only)")
    e.add_argument("--weights", help="label with these weights' detections (default: those recorded)")
    e.add_argument("--max", type=int, metavar="N", help="at most N frames, spread over the run")
    i = rs.add_parser("import-labels", help="labels corrected in CVAT (YOLO 1.1 zip) into an exported folder")
    i.add_argument("archive", metavar="CVAT.zip")
    i.add_argument("--into", required=True, metavar="DIR", help="the export's folder, or a new one")
    s.set_defaults(func=cmd_record)

    s = sub.add_parser("replay", help="a recording's frames through the detector, localiser, tracker and "
                                      "target choice again: what changed")
    s.add_argument("file", metavar="FILE.mcap")
    s.add_argument("--weights", help=f"detector weights (default {DEFAULT_WEIGHTS})")
    s.add_argument("--report", metavar="FILE.json")
    s.add_argument("--fast", action="store_true", help="as fast as possible, not at the recorded pace")
    s.add_argument("--config", dest="judge_config", metavar="NEW.toml",
                   help="judge the frames by this configuration's [grading], not the recorded one's")
    s.set_defaults(func=cmd_replay)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
        logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                            format="%(asctime)s %(levelname)s %(name)s: %(message)s")
        logging.getLogger("matplotlib").setLevel(logging.WARNING)
        logging.getLogger("canopen").setLevel(logging.WARNING)  # its INFO is every NMT change of every node
        return args.func(args)
    except UsageError as e:
        print(str(e), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # `… | head`: the reader has what it wanted
        with contextlib.suppress(OSError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
