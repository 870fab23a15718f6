"""What every stage of the cell hands to the recorder. The cell calls a Sink; the recorder (MCAP) is one,
NullSink (no recording) another. Calls must return at once: a recorder queues and writes on its own thread
(on a simulated clock only, told by simulated_clock(), it may hold the caller rather than drop)."""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from app.perception.frame import Frame


class Sink(Protocol):
    def frame(self, frame: Frame) -> None: ...

    def detections(self, stamp: float, seq: int, detections: list) -> None:
        """app.perception.detector.Detection list of the frame `seq` captured at `stamp`."""

    def observations(self, stamp: float, observations: list) -> None:
        """app.perception.localize.CuttingObservation list (world points) of the frame at `stamp`."""

    def tracks(self, stamp: float, tracks: list) -> None:
        """app.perception.tracker.TrackState list after the update at `stamp`."""

    def joints(self, stamp: float, q_command: np.ndarray, q_actual: np.ndarray) -> None: ...

    def valves(self, stamp: float, outputs: dict[str, bool]) -> None:
        """A change of the valve outputs (gripper_closed, cylinder_extended, belt_running)."""

    def target(self, stamp: float, target: dict[str, Any]) -> None:
        """The cycle chose a target: track, predicted xyz, yaw, tray cell, planned duration."""

    def cutting(self, stamp: float, record: dict[str, Any]) -> None:
        """One cutting's record (app.cell.cycle.CuttingRecord as a dict) when it is finished."""

    def state(self, stamp: float, state: str, detail: str = "") -> None:
        """A change of the cell's state, or a fault (detail says why)."""

    def truth(self, stamp: float, seq: int, truths: list) -> None:
        """The twin's only: where its cuttings truly lie in frame `seq` (app.sim.render.Truth list)."""

    def simulated_clock(self) -> None:
        """The cell runs on a simulated clock (the twin in lockstep): no deadline is real, so the sink may hold
        the caller rather than lose what it is handed."""

    def close(self) -> None: ...


def record_control(sink: Sink, stamp: float, status, last_valves: dict[str, bool]) -> dict[str, bool]:
    """The control loop's status (app.control.loop.Status) to the sink: joint setpoints and feedback every
    cycle, the valve outputs when they changed from `last_valves`. Returns the outputs now."""
    from dataclasses import asdict

    sink.joints(stamp, status.q_command, status.q_actual)
    valves = asdict(status.valves)
    if valves != last_valves:
        sink.valves(stamp, valves)
    return valves


class NullSink:
    """No recording."""

    def frame(self, frame: Frame) -> None:
        pass

    def detections(self, stamp: float, seq: int, detections: list) -> None:
        pass

    def observations(self, stamp: float, observations: list) -> None:
        pass

    def tracks(self, stamp: float, tracks: list) -> None:
        pass

    def joints(self, stamp: float, q_command: np.ndarray, q_actual: np.ndarray) -> None:
        pass

    def valves(self, stamp: float, outputs: dict[str, bool]) -> None:
        pass

    def target(self, stamp: float, target: dict[str, Any]) -> None:
        pass

    def cutting(self, stamp: float, record: dict[str, Any]) -> None:
        pass

    def state(self, stamp: float, state: str, detail: str = "") -> None:
        pass

    def truth(self, stamp: float, seq: int, truths: list) -> None:
        pass

    def simulated_clock(self) -> None:
        pass

    def close(self) -> None:
        pass
