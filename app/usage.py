"""What every command shares: the one-line usage error and its parser, the configuration and the detector as a
command loads them. Its own module, so the service's commands and the CLI that registers them need not import
each other; calib's and models' CLIs use the same."""

from __future__ import annotations

import argparse
from pathlib import Path

from app import config
from app.errors import UsageError

__all__ = ["DEFAULT_WEIGHTS", "OneLineParser", "UsageError", "load_config", "open_detector"]

DEFAULT_WEIGHTS = Path(__file__).resolve().parents[1] / "models" / "weights" / "detector.pt"


class OneLineParser(argparse.ArgumentParser):
    """argparse whose errors are a UsageError (one line, no usage dump), for every CLI of the project."""

    def error(self, message: str) -> None:
        raise UsageError(f"{self.prog}: {message}")


def load_config(path: str | None) -> config.CellConfig:
    try:
        return config.load(path)
    except config.ConfigError as e:
        raise UsageError(str(e)) from None


def open_detector(weights: str | None):
    """The detector from a weights file (the shipped one where None); UsageError naming what is wrong."""
    from app.perception.detector import Detector
    from models.weights import WeightsError

    path = weights or str(DEFAULT_WEIGHTS)
    try:
        return Detector.open(path)
    except (WeightsError, OSError, ValueError) as e:
        raise UsageError(f"detector: {str(e).splitlines()[0]}") from None
