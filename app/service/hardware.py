"""The line's parts for the cell's assembly: the LeTMC-520 (a FrameSource) and the configured CAN bus, on the
monotonic clock. What is opened here is closed by the parts' `close`, in reverse order."""

from __future__ import annotations

import logging

from app import calibration
from app.cell.assembly import Parts, StartError
from app.config import CellConfig
from app.control.clock import MonotonicClock
from app.control.settings import ControlSettings
from app.perception.letmc520 import LeTMC520, Registration
from app.perception.source import CameraError, FrameSource
from app.service.settings import ServiceSettings

log = logging.getLogger("service")

__all__ = ["StartError", "line_parts", "open_camera"]


def open_camera(settings: ServiceSettings, camera: calibration.CameraInfo) -> FrameSource:
    """The LeTMC-520 as configured, its depth registered to colour with the registration file."""
    try:
        registration = Registration.load(settings.registration)
        return LeTMC520.open(settings.camera, camera, registration)
    except (CameraError, calibration.CalibrationError) as e:
        raise StartError(f"camera: {e}") from None


def line_parts(cfg: CellConfig, source: FrameSource) -> Parts:
    """The bus opened as [bus] says, with the camera already open; StartError naming what to check."""
    from app.control.master import open_bus

    bus_s = ControlSettings.from_config(cfg).bus
    try:
        bus = open_bus(bus_s)
    except Exception as e:  # python-can raises OSError, CanError or ValueError by interface
        raise StartError(f"CAN: cannot open {bus_s.interface} {bus_s.channel}: {e} "
                         "(is the interface up? systemctl status cuttage-can0)") from None

    def close() -> None:
        try:
            source.close()
        finally:
            bus.shutdown()

    return Parts(source=source, bus=bus, clock=MonotonicClock(), close=close)
