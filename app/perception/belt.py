"""The belt's motion as commanded: what the tracker predicts with and what the cycle schedules.

The cell runs the belt (its valve is one of the cell's outputs), so where a cutting will be is not a matter
of its measured velocity alone: a stopped belt is a known zero, and a start or a stop a known ramp. The
belt's state is its gain g ∈ [0, 1], the share of its full speed; a command moves g linearly to 1 or 0 in
`ramp_s`. `travel(t0, t1)` = ∫ g dt: seconds at full speed, which times a track's full-speed velocity gives
its displacement. Commands may lie ahead (a stop scheduled for when a target reaches the end of the pick
zone); a prediction counts them, and a later command takes back what was scheduled after it.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field


@dataclass
class BeltTimeline:
    """Commands (time, running) in time order, from a known state at `t0`."""

    ramp_s: float = 0.2
    running: bool = True  # at t0, at full speed (or stopped)
    t0: float = -math.inf
    _times: list[float] = field(default_factory=list)
    _runs: list[bool] = field(default_factory=list)
    # Until this time the timeline is final (a trajectory riding the belt was planned on it): a later command for
    # an earlier time takes effect at it instead.
    fixed: float = -math.inf

    def copy(self) -> BeltTimeline:
        return BeltTimeline(self.ramp_s, self.running, self.t0, list(self._times), list(self._runs), self.fixed)

    def command(self, t: float, running: bool, final: bool = False) -> None:
        """The belt is commanded to run (or stop) at t; a command at or after t that was scheduled goes. Before
        `fixed` a command moves to it, but for a `final` one (the valve's switch as it happened, a stop)."""
        if not final and t < self.fixed:
            t = self.fixed
        i = bisect.bisect_left(self._times, t)
        del self._times[i:], self._runs[i:]
        self._times.append(t)
        self._runs.append(running)

    def commanded(self, t: float) -> bool:
        """What the belt is commanded to do at t (the last command at or before it)."""
        i = bisect.bisect_right(self._times, t)
        return self._runs[i - 1] if i else self.running

    def scheduled(self, after: float) -> list[tuple[float, bool]]:
        """The commands after `after` (what is yet to be sent)."""
        i = bisect.bisect_right(self._times, after)
        return list(zip(self._times[i:], self._runs[i:], strict=True))

    def forget_before(self, t: float) -> None:
        """Fold the commands before t into the starting state (they no longer matter once every track is
        newer than t)."""
        g = self.gain(t)
        if g != (1.0 if self.commanded(t) else 0.0):  # mid-ramp: keep the history that explains it
            return
        i = bisect.bisect_right(self._times, t)
        del self._times[:i], self._runs[:i]
        self.running, self.t0 = g == 1.0, t

    def gain(self, t: float) -> float:
        """The share of full speed at t."""
        g = target = 1.0 if self.running else 0.0
        last = self.t0
        for tc, run in zip(self._times, self._runs, strict=True):
            if tc > t:
                break
            g = _ramped(g, target, tc - last, self.ramp_s)
            last, target = tc, (1.0 if run else 0.0)
        return _ramped(g, target, t - last, self.ramp_s)

    def travel(self, t0: float, t1: float) -> float:
        """∫ gain dt from t0 to t1 (s at full speed; negative where t1 < t0)."""
        if t1 < t0:
            return -self.travel(t1, t0)
        total, g, t = 0.0, self.gain(t0), t0
        i = bisect.bisect_right(self._times, t0)
        while t < t1:
            tc = self._times[i] if i < len(self._times) else math.inf
            target = 1.0 if (self._runs[i - 1] if i else self.running) else 0.0
            end = min(tc, t1)
            total += _ramp_integral(g, target, end - t, self.ramp_s)
            g, t = _ramped(g, target, end - t, self.ramp_s), end
            i += 1
        return total

    def stop_for(self, now: float, travel_left: float) -> float:
        """The time to command a stop so that the belt travels `travel_left` (s at full speed) from now until
        it stands; now where that is already too little, math.inf where it stands before that anyway."""
        if not self.commanded(now):
            return math.inf
        # A stop at ts travels travel(now, ts) + the ramp down from gain(ts): ramp_s · g² / 2.
        def travelled(ts: float) -> float:
            return self.travel(now, ts) + 0.5 * self.ramp_s * self.gain(ts) ** 2

        if travelled(now) >= travel_left:
            return now
        lo, hi = now, now + travel_left + self.ramp_s + 1.0
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if travelled(mid) < travel_left else (lo, mid)
        return lo


def _ramped(g: float, target: float, dt: float, ramp_s: float) -> float:
    if ramp_s <= 0:
        return target
    step = dt / ramp_s
    return min(target, g + step) if target > g else max(target, g - step)


def _ramp_integral(g: float, target: float, dt: float, ramp_s: float) -> float:
    """∫ gain over dt from gain g ramping towards target at 1/ramp_s, then staying there."""
    if dt <= 0:
        return 0.0
    if ramp_s <= 0 or g == target:
        return target * dt
    t_ramp = min(dt, abs(target - g) * ramp_s)
    g_end = _ramped(g, target, t_ramp, ramp_s)
    return 0.5 * (g + g_end) * t_ramp + target * (dt - t_ramp)
