"""python -m app config check FILE: every section of a cell configuration, and the files it names, checked
the way the service will read them at start. Exit 0 when usable, 2 with the first problem in one line."""

from __future__ import annotations

import os
from pathlib import Path

from app import calibration, config
from app.cell.grading import GradingConfig
from app.cell.values import CycleConfig, GripperConfig
from app.control import rtcore
from app.control.settings import ControlSettings
from app.panel import settings as panel_settings
from app.record.recorder import RecordingSettings
from app.service import settings as service_settings


def check(path: Path | str) -> str:
    """A one-line summary of a valid file; raises ConfigError or CalibrationError with the first problem."""
    cfg = config.load(path)  # arm, tool, layout, insertion
    control = ControlSettings.from_config(cfg)  # bus, valves, control
    svc = service_settings.from_config(cfg)  # service, camera
    cycle = CycleConfig.from_config(cfg)  # motion
    GripperConfig.from_config(cfg)  # gripper
    GradingConfig.from_config(cfg)  # grading
    RecordingSettings.from_config(cfg)  # recording
    panel = panel_settings.from_config(cfg)  # panel
    stream = _stream(cfg.path, control)
    calibration.load_camera(svc.camera_calibration)
    he = calibration.load_handeye(svc.handeye)
    _weights(cfg.path, svc.weights)
    built = _builds(cfg, control, he.T_base_camera)
    b = control.bus
    return (f"{path}: ok: mode {svc.mode}; planner {cycle.method}; bus {b.interface} {b.channel} at {b.bitrate} bit/s, "
            f"SYNC {b.period * 1e3:g} ms; stream {stream}; valves {control.valves.backend}; socket {svc.socket}; "
            f"data {svc.data_dir}; panel {_panel(panel)}; {built}")


def _panel(p: panel_settings.PanelSettings) -> str:
    if not p.enabled:
        return "off"
    return f"{p.listen}:{p.port}" + (" (commands need a login)" if p.login_required else "")


MAX_TRAY_CELLS = 512  # the layout's cells; a plug tray has 32 to 288


def _weights(path: Path | str, weights: str | None) -> None:
    if weights is None:
        return
    p = Path(weights)
    if not p.is_file() or not os.access(p, os.R_OK):
        raise config.ConfigError(path, "service.weights", "a readable weights file (.pt or .onnx)", str(p))


def _builds(cfg: config.CellConfig, control: ControlSettings, T_base_camera) -> str:
    """What the cell builds at start, built here (the arm model, the cell's geometry, the cycle with the
    inclination table of every tray cell), and what would leave it running for ever doing nothing (a pick
    zone out of reach, a belt faster than the arm). ConfigError with the first problem in one line."""
    import math

    import numpy as np

    from app import layout
    from app.cell.assembly import make_cycle
    from app.errors import CellError, PlanningError
    from app.kinematics import ik
    from app.kinematics.model import ArmModel
    from app.perception import pipeline

    t = cfg.tray
    if t.rows * t.cols > MAX_TRAY_CELLS:
        raise config.ConfigError(cfg.path, "tray.rows", f"a tray of at most {MAX_TRAY_CELLS} cells",
                                 f"{t.rows} × {t.cols}")
    if cfg.belt.speed >= cfg.arm.max_tcp_speed:
        raise config.ConfigError(cfg.path, "belt.speed", f"slower than the arm's TCP limit "
                                 f"(arm.max_tcp_speed {cfg.arm.max_tcp_speed} m/s): the arm could never catch a "
                                 "cutting", cfg.belt.speed)
    try:
        with np.errstate(all="raise"):
            model = ArmModel.from_config(cfg)
            cycle = make_cycle(cfg, model, None, pipeline.tracker(cfg), None, T_base_camera, period=control.period)
    except config.ConfigError:
        raise
    except (CellError, ValueError, ArithmeticError, np.linalg.LinAlgError) as e:  # what the start would fail with
        why = str(e).splitlines()[0] if str(e) else ""
        raise config.ConfigError(cfg.path, "<cell>", f"a cell that can be built (it fails with "
                                 f"{type(e).__name__}: {why})") from None
    alphas = cycle.transfers.alpha  # every cell has one, or the build above failed naming the cell
    (x0, x1), (y0, y1) = cfg.belt.pick_x, cfg.belt.pick_y
    out = []
    for x in (x0, x1):
        for y in (y0, y1):
            pose = layout.grasp_pose(0.0, np.array([x, y, cfg.belt.height]))
            try:
                ok = any(sol.within_limits for sol in ik.solve(model, pose))
            except PlanningError:  # Unreachable: out of reach (a bug is no answer: it is raised)
                ok = False
            if not ok:
                out.append(f"({x:g}, {y:g})")
    if out:
        raise config.ConfigError(cfg.path, "belt.pick_x", "a pick zone the arm reaches at belt height (out of "
                                 f"reach: {', '.join(out)})")
    return f"tray of {len(alphas)} cells reachable at {math.degrees(min(alphas)):.0f}°–" \
           f"{math.degrees(max(alphas)):.0f}°; pick zone in reach"


def _stream(path: Path | str, control: ControlSettings) -> str:
    """Which setpoint stream will run; ConfigError where control.rt_core = "c" cannot."""
    why = rtcore.why_not()
    if why is None and control.valves.backend != "canopen":
        why = 'the valves are on GPIO (the core drives them on the bus only: valves.backend = "canopen")'
    if control.rt_core == "c" and why is not None:
        raise config.ConfigError(path, "control.rt_core", f'"python" or "auto" ({why})', "c")
    if control.rt_core == "python" or why is not None:
        return "python loop" + (f" ({why})" if control.rt_core == "auto" else "")
    return "real-time core"
