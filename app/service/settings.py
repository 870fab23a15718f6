"""The [service] and [camera] sections of the cell configuration: how the service runs and where it keeps
its state. Relative paths are relative to the configuration file's folder."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from app import calibration
from app.config import CellConfig, ConfigError, Reader, toml
from app.perception.letmc520 import DEFAULT_REGISTRATION, CameraSettings

MODES = ("sim", "hardware")


@dataclass(frozen=True)
class ServiceSettings:
    mode: str  # "sim": the twin; "hardware": the LeTMC-520 and the drives on [bus]
    socket: Path  # the operator's control socket
    socket_group: str = field(metadata=toml())  # group allowed to command the cell ("" leaves the process's own)
    data_dir: Path  # tray book
    recording_dir: Path
    stop_timeout: float  # s a stop may take before the current cutting is aborted
    camera_calibration: Path = field(metadata=toml("calibration", table="camera"))
    handeye: Path = field(metadata=toml(table="camera"))
    registration: Path = field(metadata=toml(table="camera"))  # depth camera and its place against the colour camera
    camera: CameraSettings
    weights: Path | None = field(metadata=toml())  # detector weights; None: the shipped models/weights/detector.pt
    detector_threads: int  # CPU threads of the detector: the rest stay free for the control loop


def _path(r: Reader, key: str, base: Path, default: Path | None = None) -> Path:
    if default is not None and not r.has(key):
        return default
    text = r.string(key)
    if not text:
        raise ConfigError(r.path, f"{r.prefix}{key}", "a non-empty path", text)
    p = Path(text)
    return p if p.is_absolute() else base / p


def from_config(cfg: CellConfig) -> ServiceSettings:
    base = Path(cfg.path).resolve().parent
    s = cfg.section("service")
    mode = s.string("mode")
    if mode not in MODES:
        raise ConfigError(cfg.path, "service.mode", f"one of {', '.join(MODES)}", mode)
    cam = cfg.section("camera")
    camera = CameraSettings.from_config(cfg)
    if not camera.colour_device:
        raise ConfigError(cfg.path, "camera.colour_device", "a device path (e.g. /dev/video0)", "")
    return ServiceSettings(
        mode=mode,
        socket=_path(s, "socket", base),
        socket_group=s.string("socket_group") if s.has("socket_group") else "",
        data_dir=_path(s, "data_dir", base),
        recording_dir=_path(s, "recording_dir", base),
        stop_timeout=s.number("stop_timeout", positive=True),
        camera_calibration=_path(cam, "calibration", base, calibration.DEFAULT_CAMERA),
        handeye=_path(cam, "handeye", base, calibration.DEFAULT_HANDEYE),
        registration=_path(cam, "registration", base, DEFAULT_REGISTRATION),
        camera=camera,
        weights=_path(s, "weights", base) if s.has("weights") else None,
        detector_threads=s.integer("detector_threads") if s.has("detector_threads") else 1,
    )
