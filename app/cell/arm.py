"""The cycle's Arm on the control loop: the one adapter, whichever scheduler runs the loop's cycles."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from app.control.loop import Mode
from app.control.stream import SetpointStream
from app.control.valves import ValveOutputs
from app.planning.trajectory import JointTrajectory

VALVE_FIELDS = {"gripper": "gripper_closed", "push": "cylinder_extended", "belt": "belt_running"}


class LoopArm:
    """Commands go through the loop's queue and take effect at its next cycle; state is read from its Status."""

    def __init__(self, loop: SetpointStream) -> None:
        self.loop = loop
        self._outputs = ValveOutputs()
        self._played_at: int | None = None  # the loop's cycle when a play() was queued, until it shows

    def play(self, traj: JointTrajectory) -> None:
        self._played_at = self.loop.status.cycle
        self.loop.play(traj)

    def busy(self) -> bool:
        st = self.loop.status
        if self._played_at is not None:
            # A queued trajectory is taken at the start of the next cycle, which then publishes MOVING.
            if st.mode is Mode.MOVING or st.cycle >= self._played_at + 2:
                self._played_at = None
            else:
                return True
        return st.mode is Mode.MOVING

    def joints(self) -> np.ndarray:
        # Where the loop holds the arm: a new trajectory must start exactly there.
        return self.loop.status.q_command.copy()

    def set_valve(self, name: str, on: bool) -> None:
        self._outputs = replace(self._outputs, **{VALVE_FIELDS[name]: on})
        self.loop.set_valves(self._outputs)

    def stop(self, cause: str) -> None:
        if self.loop.status.fault is None:
            self.loop.request_stop(cause)
        # What the loop's fault left at the valves: a later change starts from there, not from before the fault.
        self._outputs = self._outputs.safe()

    def alive(self) -> None:
        """The cell's call-in to the stream's host watchdog, between steps too (while it plans)."""
        self.loop.host_alive()

    def gripper_closed_empty(self) -> bool | None:
        return self.loop.status.inputs.gripper_closed

    def fault(self) -> str | None:
        f = self.loop.status.fault
        return None if f is None else str(f)
