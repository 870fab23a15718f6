"""The command line's recording commands: `record info`, `replay`, and the recorder of `run`."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from app import calibration
from app.config import CellConfig, ConfigError
from app.record import reader
from app.record.reader import RecordingError


def info(path: str, as_json: bool) -> int:
    """Print what a file holds; 0 when it was closed cleanly, 1 when it was cut short."""
    d = reader.info(path)
    print(json.dumps(d) if as_json else reader.format_info(d))
    return 0 if d["closed_cleanly"] else 1


def replay(path: str, detector, weights: str, report_path: str | None, fast: bool, grading=None) -> int:
    from app.files import OutputError, check_writable, write_atomic
    from app.record import replay as rp
    from app.record.recorder import sha256
    from app.usage import UsageError

    try:
        if report_path:  # before the replay, not after it
            check_writable(report_path, "app replay: --report")
    except OutputError as e:
        raise UsageError(str(e)) from None
    rep = rp.replay(path, detector, sha256(weights), fast=fast, progress=True, grading=grading)
    print(rp.format_report(rep))
    if report_path:
        write_atomic(report_path, json.dumps(rep, indent=1))
    return 0


def run_sink(cfg: CellConfig, record: str | None, weights: str):
    """The recorder for `run`: to `record` where given, else None (no recording)."""
    from app.record.recorder import RecordingSettings, for_cell

    try:
        settings = RecordingSettings.from_config(cfg)
    except ConfigError as e:
        raise RecordingError(str(e)) from None
    if not record:
        return None
    path = Path(record)
    if path.suffix != ".mcap":
        raise RecordingError(f"{path}: a recording's name ends in .mcap")
    rec = for_cell(path, cfg, weights, calibration.DEFAULT_CAMERA, calibration.DEFAULT_HANDEYE, settings)
    print(f"recording to {path}", file=sys.stderr)
    return rec
