"""JointTrajectory: the value the control loop samples at any time for position, velocity, acceleration."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np


class Segment(Protocol):
    duration: float

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Local times (M,) in [0, duration] → q, qd, qdd, each (M, 6)."""
        ...


@dataclass(frozen=True)
class PolySegment:
    """Per-joint polynomial in local time: coeffs (6, n+1), ascending powers."""

    coeffs: np.ndarray
    duration: float

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        c = self.coeffs
        n = c.shape[1]
        t = np.asarray(t, dtype=float)[:, None]
        q = np.zeros((t.shape[0], 6))
        qd = np.zeros_like(q)
        qdd = np.zeros_like(q)
        # Horner for the value and its first two derivatives at once.
        for k in range(n - 1, -1, -1):
            qdd = qdd * t + 2.0 * qd
            qd = qd * t + q
            q = q * t + c[:, k]
        return q, qd, qdd


@dataclass(frozen=True)
class JointTrajectory:
    """Segments played one after the other from t = 0; held at the last point after the end."""

    segments: tuple[Segment, ...]
    starts: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        durations = [s.duration for s in self.segments]
        object.__setattr__(self, "starts", np.concatenate([[0.0], np.cumsum(durations)]))

    @property
    def duration(self) -> float:
        return float(self.starts[-1])

    @property
    def segment_times(self) -> list[float]:
        return [float(s.duration) for s in self.segments]

    def sample_many(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """q, qd, qdd (M, 6) at times t (M,); past the end the arm rests at the goal."""
        t = np.clip(np.asarray(t, dtype=float), 0.0, self.duration)
        idx = np.clip(np.searchsorted(self.starts, t, side="right") - 1, 0, len(self.segments) - 1)
        q = np.empty((t.size, 6))
        qd = np.empty_like(q)
        qdd = np.empty_like(q)
        for i, seg in enumerate(self.segments):
            m = idx == i
            if m.any():
                q[m], qd[m], qdd[m] = seg.sample(np.clip(t[m] - self.starts[i], 0.0, seg.duration))
        end = t >= self.duration
        qd[end] = 0.0
        qdd[end] = 0.0
        return q, qd, qdd

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        q, qd, qdd = self.sample_many(np.array([t]))
        return q[0], qd[0], qdd[0]

    def grid(self, rate: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Samples at `rate` Hz from 0 to the end inclusive: t, q, qd, qdd."""
        n = int(np.floor(self.duration * rate + 1e-9)) + 1
        t = np.arange(n) / rate
        if t[-1] < self.duration:
            t = np.append(t, self.duration)
        return (t, *self.sample_many(t))
