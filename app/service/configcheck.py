"""python -m app config check FILE: every section of a cell configuration, and the files it names, checked
the way the service will read them at start. Exit 0 when usable, 2 with the first problem in one line."""

from __future__ import annotations

import sys
from pathlib import Path

from app import calibration, config
from app.cell.cycle import CycleConfig
from app.control import rtcore
from app.control.settings import ControlSettings
from app.record.recorder import RecordingSettings
from app.service import settings as service_settings

# Sections some part of the cell reads; another one is most likely a typo and is named on stderr.
KNOWN_SECTIONS = ("arm", "tool", "layout", "insertion", "motion", "bus", "valves", "control", "service", "camera",
                  "recording")


def check(path: Path | str) -> str:
    """A one-line summary of a valid file; raises ConfigError or CalibrationError with the first problem."""
    cfg = config.load(path)  # arm, tool, layout, insertion
    control = ControlSettings.from_config(cfg)  # bus, valves, control
    svc = service_settings.from_config(cfg)  # service, camera
    cycle = CycleConfig.from_config(cfg)  # motion
    RecordingSettings.from_config(cfg)  # recording
    stream = _stream(cfg.path, control)
    calibration.load_camera(svc.camera_calibration)
    calibration.load_handeye(svc.handeye)
    for name in cfg.tables:
        if name not in KNOWN_SECTIONS:
            print(f"{path}: section [{name}] is read by no part of the cell (a typo?)", file=sys.stderr)
    b = control.bus
    return (f"{path}: ok: mode {svc.mode}; planner {cycle.method}; bus {b.interface} {b.channel} at {b.bitrate} bit/s, "
            f"SYNC {b.period * 1e3:g} ms; stream {stream}; valves {control.valves.backend}; socket {svc.socket}; "
            f"data {svc.data_dir}")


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
