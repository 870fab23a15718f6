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


def export(files: list[str], out: str, select: str, labels: str, weights: str | None, most: int | None) -> int:
    from app.record import export as ex
    from app.usage import open_detector
    from models.yolov5s import CLASS_NAMES

    detector, names = None, list(CLASS_NAMES)
    if weights:
        detector = open_detector(weights)
        if list(detector.backend.names) != names:
            raise ex.ExportError(f"{weights}: classes {list(detector.backend.names)}; the cell's detector takes "
                                 f"{names} in that order, and training refuses others")
    rep = ex.export(files, Path(out), ex.Selection.parse(select), labels, detector, names, most,
                    progress=lambda line: print(line, file=sys.stderr))
    images, files = reader.counted(rep["images"], "image"), reader.counted(rep["recordings"], "recording")
    print(f"{rep['out']}: {images} from {files} "
          f"(train {rep['train']}, val {rep['val']}), labels from the {rep['labels']}; sources.csv says where each "
          "came from, cvat.zip is for CVAT (import as 'YOLO 1.1')")
    return 0


def import_labels(archive: str, into: str) -> int:
    from app.record import labels
    from models.yolov5s import CLASS_NAMES

    names = list(CLASS_NAMES)
    spec = Path(into) / "data.yaml"
    if spec.is_file():  # the folder's own classes, which training will check against the detector's
        from models.data import DatasetError, read_spec

        try:
            names = read_spec(spec).names
        except DatasetError as e:
            raise labels.ExportError(str(e)) from None
    rep = labels.import_labels(Path(archive), Path(into), names)
    left = f", {rep['not_in_archive']} image(s) not in the archive left as they were" if rep["not_in_archive"] else ""
    print(f"{rep['into']}: {rep['changed']} label file(s) written, {rep['unchanged']} unchanged{left}")
    return 0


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
