"""The service's subcommands: serve (the one process under systemd), ctl (the operator's client) and
config check. This module composes the cell: it alone picks the simulated or the hardware parts."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from dataclasses import replace
from pathlib import Path

from app.config import CellConfig, ConfigError
from app.record.sink import Sink
from app.service.settings import ServiceSettings

DEFAULT_SOCKET = Path("/run/cuttage/ctl.sock")

# Exit codes of ctl: 0 done, 1 the cell refused the command (or, for status, its loop is not stepping),
# 2 bad usage, 3 the service cannot be reached.
CTL_REFUSED, CTL_UNREACHABLE = 1, 3
STALE_S = 5.0  # s: a status this old means the control loop is stuck


def recorder(cfg: CellConfig, s: ServiceSettings, weights: str) -> Sink:
    """The service records every start into its recording folder, one MCAP file each."""
    from app.record.recorder import RecordingError, RecordingSettings, for_cell
    from app.usage import UsageError

    path = s.recording_dir / time.strftime("cell-%Y%m%d-%H%M%S.mcap")
    try:
        return for_cell(path, cfg, weights, s.camera_calibration, s.handeye, RecordingSettings.from_config(cfg))
    except (RecordingError, ConfigError) as e:
        raise UsageError(f"recording: {e}") from None


def register(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("serve", help="run the cell as a service (systemd notify, watchdog, control socket)")
    s.add_argument("--sim", action="store_true", help="the simulated cell, whatever service.mode says")
    s.add_argument("--socket", type=Path, help="control socket (default: service.socket)")
    s.add_argument("--socket-group", help="group of the control socket (default: service.socket_group)")
    s.add_argument("--data-dir", type=Path, help="tray book folder (default: service.data_dir)")
    s.add_argument("--recording-dir", type=Path, help="recordings (default: service.recording_dir)")
    s.add_argument("--stop-timeout", type=float, help="s to finish the current cutting on SIGTERM")
    s.add_argument("--weights", help="detector weights (default: service.weights)")
    s.add_argument("--cuttings", type=int, default=32, help="sim: cuttings (3× as many fed)")
    s.add_argument("--seed", type=int, default=0, help="sim: the twin's seed")
    s.add_argument("--disordered", action="store_true", help="sim: cuttings at any yaw, touching")
    s.add_argument("--threaded", action="store_true",
                   help="sim: the twin in real time under the service's threads (default: lockstep, paced)")
    s.add_argument("--panel-port", type=int, help="the operator's panel on this port (0: any free one; "
                                                   "default: panel.port)")
    s.add_argument("--no-panel", action="store_true", help="no operator's panel, whatever panel.enabled says")
    s.set_defaults(func=cmd_serve)

    s = sub.add_parser("panel", help="the operator's panel: its password hash, its systemd drop-in")
    ps = s.add_subparsers(dest="panel_cmd", required=True, parser_class=type(s))
    ps.add_parser("hash-password", help="read a password (twice) and print the line for panel.password_hash")
    ps.add_parser("socket-unit", help="print systemd's cuttage.socket for the panel (empty with it disabled)")
    s.set_defaults(func=cmd_panel)

    from app.service.ctlsocket import COMMANDS

    s = sub.add_parser("ctl", help="command the running cell service")
    s.add_argument("command", choices=COMMANDS)
    s.add_argument("--socket", type=Path, help=f"control socket (default: --config's service.socket, else "
                                                f"{DEFAULT_SOCKET})")
    s.add_argument("--json", action="store_true", help="the reply as JSON")
    s.add_argument("--timeout", type=float, default=5.0, help="s to wait for the answer")
    s.set_defaults(func=cmd_ctl)

    s = sub.add_parser("config", help="cell configuration tools")
    cs = s.add_subparsers(dest="config_cmd", required=True, parser_class=type(s))
    c = cs.add_parser("check", help="validate a configuration file (exit 0 when usable, 2 when not)")
    c.add_argument("file")
    s.set_defaults(func=cmd_config)


def cmd_config(args: argparse.Namespace) -> int:
    from app.calibration import CalibrationError
    from app.config import ConfigError
    from app.service import configcheck
    from app.usage import UsageError

    try:
        print(configcheck.check(args.file))
    except (ConfigError, CalibrationError) as e:
        raise UsageError(str(e)) from None
    return 0


def cmd_panel(args: argparse.Namespace) -> int:
    from app.config import ConfigError
    from app.panel import auth
    from app.panel import settings as panel_settings
    from app.usage import UsageError, load_config

    if args.panel_cmd == "hash-password":
        import getpass

        if sys.stdin.isatty():
            pw = getpass.getpass("panel password: ")
            if getpass.getpass("again: ") != pw:
                raise UsageError("app panel hash-password: the two passwords differ; nothing printed")
        else:
            pw = sys.stdin.readline().rstrip("\n")
        if len(pw) < 8:
            raise UsageError("app panel hash-password: a password of at least 8 characters, please")
        print(f'password_hash = "{auth.hash_password(pw)}"')
        return 0
    try:
        ps = panel_settings.from_config(load_config(args.config))
    except ConfigError as e:
        raise UsageError(str(e)) from None
    sys.stdout.write(panel_settings.socket_unit(ps))
    return 0


def _settings(args: argparse.Namespace):
    from app.config import ConfigError
    from app.service import settings as service_settings
    from app.usage import UsageError, load_config

    cfg = load_config(args.config)
    try:
        s = service_settings.from_config(cfg)
    except ConfigError as e:
        raise UsageError(str(e)) from None
    return cfg, s


def cmd_ctl(args: argparse.Namespace) -> int:
    from app.service.ctlsocket import CtlError, request
    from app.usage import UsageError

    path = args.socket or (_settings(args)[1].socket if args.config else DEFAULT_SOCKET)
    if not args.timeout > 0:
        raise UsageError(f"app ctl: --timeout must be a positive number of seconds, got {args.timeout:g}")
    try:
        reply = request(path, args.command, args.timeout)
    except CtlError as e:
        print(f"app ctl: {e}", file=sys.stderr)
        return CTL_UNREACHABLE
    if not reply["ok"]:
        print(f"app ctl: {reply.get('error', 'refused')}", file=sys.stderr)
        return CTL_REFUSED
    if args.json:
        print(json.dumps(reply.get("status", reply)))
    elif args.command == "status":
        print(_status_text(reply["status"]))
    else:
        print(f"{args.command}: ok (the cell is {reply.get('state', '?')})")
    if args.command == "status" and reply["status"]["age_s"] > STALE_S:
        return CTL_REFUSED
    return 0


def _status_text(s: dict) -> str:
    tray, ctl = s["tray"], s["control"]
    lines = [
        f"cell      {s['state']} ({s['phase']}){'; ' + s['waiting'] if s['waiting'] else ''} [{s['mode']}]",
        f"tray      {tray['id']}: {tray['planted']}/{tray['cells']} planted, {tray['failed']} failed, "
        f"{tray['unknown']} unknown, next cell {tray['next_cell']}",
        f"cuttings  {s['cuttings']['handled']} handled, {s['cuttings']['planted']} planted since start",
        f"control   {ctl['mode']}" + (f", FAULT {ctl['fault']}" if ctl["fault"] else "")
        + "; valves " + ", ".join(f"{k} {'on' if v else 'off'}" for k, v in ctl["valves"].items()),
    ]
    if s.get("fault_advice"):
        lines.append(f"to do     {s['fault_advice']}")
    if s.get("real_time") is not None:
        lines.append(f"sim       {100 * s['real_time']:.0f} % of real time")
    if s["age_s"] > 2.0:
        lines.append(f"WARNING   this status is {s['age_s']:.1f} s old: the control loop is not stepping")
    return "\n".join(lines)


def cmd_serve(args: argparse.Namespace) -> int:
    from app import calibration
    from app.cell.traybook import TrayBookError
    from app.config import ConfigError
    from app.panel import settings as panel_settings
    from app.panel.server import PanelError
    from app.service.ctlsocket import ControlServer, CtlError, SocketPathTaken
    from app.service.hardware import StartError
    from app.service.notify import Notifier
    from app.service.runtime import Service
    from app.usage import DEFAULT_WEIGHTS, UsageError, open_detector

    # Under systemd stdout is the journal: one line per event, no timestamps (journald has them).
    sys.stdout.reconfigure(line_buffering=True)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, stream=sys.stdout, force=True,
                        format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("canopen").setLevel(logging.WARNING)  # its SDO and NMT chatter at boot is not events
    log = logging.getLogger("service")
    cfg, s = _settings(args)
    s = replace(s, mode="sim" if args.sim else s.mode, socket=args.socket or s.socket,
                socket_group=s.socket_group if args.socket_group is None else args.socket_group,
                data_dir=args.data_dir or s.data_dir, recording_dir=args.recording_dir or s.recording_dir,
                stop_timeout=s.stop_timeout if args.stop_timeout is None else args.stop_timeout)
    if s.stop_timeout <= 0:
        raise UsageError("app serve: --stop-timeout must be positive")
    if args.cuttings < 1:
        raise UsageError("app serve: --cuttings must be at least 1")
    try:
        ps = panel_settings.from_config(cfg)
    except ConfigError as e:
        raise UsageError(str(e)) from None
    if args.panel_port is not None:
        if not 0 <= args.panel_port <= 65535:
            raise UsageError("app serve: --panel-port must be a port, 0 to 65535")
        ps = replace(ps, port=args.panel_port)
    notifier = Notifier()
    log.info("starting: %s cell, configuration %s", s.mode, cfg.path)
    notifier.status("starting: calibration")
    from calib.check import verify

    verdict = verify(s.camera_calibration, s.handeye)
    if not verdict.ok:
        raise UsageError(f"calibration refused: {'; '.join(verdict.reasons)}")
    camera = calibration.load_camera(s.camera_calibration)
    log.info("calibration: %s, %s", s.camera_calibration, s.handeye)
    for d in (s.data_dir, s.recording_dir):
        try:
            d.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise UsageError(f"app serve: cannot create {d}: {e.strerror}") from None
    source = None
    try:
        if s.mode == "hardware":
            from app.service.hardware import open_camera

            notifier.status("starting: camera")
            source = open_camera(s, camera)
        notifier.status("starting: detector (load and warm-up)")
        import torch

        torch.set_num_threads(s.detector_threads)
        weights = args.weights or (str(s.weights) if s.weights else DEFAULT_WEIGHTS)
        detector = open_detector(weights)
        log.info("detector loaded and warmed up")
        sink = recorder(cfg, s, weights)
        log.info("recording to %s", sink.path)
        notifier.status("starting: bus and drives")
        try:
            cell = _compose(cfg, s, source, detector, sink, camera, args)
        except BaseException:
            sink.close()
            raise
        source = None  # the cell owns it now
        panel = None
        try:
            service = Service(cell, s, sink, notifier)
            server = ControlServer(s.socket, s.socket_group, service.handle)
            server.start()
            service.socket_alive = server.alive
            if ps.enabled and not args.no_panel:
                try:
                    panel = _panel(cell, service, ps, camera)
                except PanelError as e:  # the cell runs on without its page: ctl still commands it
                    log.error("%s; the cell runs without its panel (python -m app ctl still works)", e)
        except BaseException as e:
            if panel is not None:
                panel.close()
            cell.close()
            sink.close()
            if isinstance(e, SocketPathTaken):
                raise UsageError(f"app serve: {e}") from None
            if isinstance(e, CtlError):
                raise StartError(str(e)) from None
            raise
        try:
            return service.run()
        finally:
            if panel is not None:
                panel.close()
            server.close()
    except ConfigError as e:
        raise UsageError(str(e)) from None
    except TrayBookError as e:  # a fault in a file: systemd must not retry (exit 2), a person must look
        print(f"app serve: {e}", file=sys.stderr)
        notifier.status(f"failed: {e}")
        return 2
    except (StartError, ValueError) as e:
        print(f"app serve: {e}", file=sys.stderr)
        notifier.status(f"failed: {e}")
        return 1
    finally:
        if source is not None:
            source.close()


def _panel(cell, service, ps, camera):
    """The operator's panel on the service's status and commands, its live view tapped off the pipeline."""
    from app.panel.camera import attach
    from app.panel.server import PanelServer, inherited_socket

    view = attach(cell.cell, camera, ps.camera_fps, lambda: service._snapshot)
    try:
        panel = PanelServer(service.handle, ps, view, inherited_socket())
        panel.start()
    except BaseException:
        view.close()
        raise
    return panel


def _compose(cfg, s, source, detector, sink: Sink, camera, args: argparse.Namespace):
    """The one assembly on the configured plant's parts, under its scheduler: the line's in real time; the
    twin's in real time with --threaded, else lockstep paced to the wall clock by the service. A failure on
    the way closes what was opened, in reverse order (the camera too)."""
    from app import calibration
    from app.cell.assembly import Calibration, Cell
    from app.cell.schedule import Lockstep, RealTime

    calib = Calibration(camera, calibration.load_handeye(s.handeye).T_base_camera)
    plant = None
    if s.mode == "sim":
        from app.sim.cell import twin_parts
        from app.sim.plant import SimConfig, TwinPlant, TwinProcess

        sc = SimConfig(cuttings=args.cuttings, seed=args.seed, disordered=args.disordered)
        plant = TwinProcess(cfg, sc) if args.threaded else TwinPlant(cfg, sc)
        parts = twin_parts(plant)
    else:
        from app.service.hardware import line_parts

        try:
            parts = line_parts(cfg, source)
        except BaseException:
            source.close()
            raise
    try:
        cell = Cell(cfg, parts, detector, calib, s.data_dir, sink)  # the tray book survives a restart
    except BaseException:
        parts.close()
        raise
    # Either scheduler closes cell and parts itself if the drives will not enable.
    if plant is not None and not args.threaded:
        return Lockstep(cell, plant, sc.frame_rate, sc.perception_latency)
    scheduler = RealTime(cell)
    if plant is not None:
        try:
            plant.start_world()
        except BaseException:
            scheduler.close()
            raise
    return scheduler
