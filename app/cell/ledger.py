"""The pick zone's ledger: every cutting that left the zone untaken, once, with why (the report's `refused`, the
graded-out `rejected`), and each grading verdict into the recording as it is first made.

A cutting is counted once: its other petioles (leaf pairs up its stem, a node seen twice) are of the same
cutting, and a track counted before one it proves to be up the stem of is taken back; a track the gripper
took, or one never confirmed (a leaf's glint), is no cutting that left.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from app.cell.grading import Grader
from app.cell.targets import Targets
from app.config import CellConfig
from app.perception.tracker import TrackState
from app.record.sink import Sink

log = logging.getLogger("cell")

SAME_STEM_LENGTH = 0.09  # m up the stem from a petiole where another petiole is of the same cutting (the tracker's)
# m between the cut ends paired with two petioles on one axis beyond which they are of two cuttings (two tracks of one
# petiole differ by a few mm where one was paired with a root or a leaf's edge)
OTHER_END = 0.03
SCAN_S = 0.1  # s between looks: tracks change only with frames


class ZoneLedger:
    def __init__(self, cfg: CellConfig, grader: Grader, targets: Targets, sink: Sink) -> None:
        self.cfg, self.grader, self.targets, self.sink = cfg, grader, targets, sink
        # Tracks that left the pick zone untaken, and why the cell refused each (`left`), or why grading rejected
        # it (`rejected`); where each was last seen (x, y).
        self.left: dict[int, str] = {}
        self.rejected: dict[int, str] = {}
        self.left_xy: dict[int, tuple[float, float]] = {}
        self._left_axis: dict[int, tuple[float, float]] = {}  # (yaw, petiole → cut end length) as each left
        self._axis_seen: dict[int, tuple[float, float]] = {}
        self._same: set[int] = set()  # tracks on the stem of a cutting counted as it left
        self._announced: set[int] = set()  # verdicts recorded
        self._last_seen: dict[int, tuple[float, float]] = {}
        self._gone: set[int] = set()  # tracks whose cutting the gripper took
        self._real: set[int] = set()  # tracks once confirmed: cuttings (an unconfirmed one may be a leaf's glint)
        self._scan_at = 0.0

    def gone(self, idents: list[int]) -> None:
        """Tracks whose cutting the gripper took (its petioles up the stem rose with it): none left the zone."""
        self._gone.update(idents)

    def scan(self, now: float, tracker, taken: set[int]) -> None:
        """Tracks gone past the pick zone untaken (or lost beyond its end), counted with why they were refused;
        every SCAN_S. `taken`: the tracks gone for."""
        if now < self._scan_at:
            return
        self._scan_at = now + SCAN_S
        end = self.cfg.belt.pick_x[1]
        tracks = tracker.tracks()
        self._real.update(t.ident for t in tracks if t.confirmed)
        self._announce(now, tracks)
        seen = {t.ident: (float(t.xy[0]), float(t.xy[1])) for t in tracks}
        axes = {t.ident: (float(t.yaw), float(t.stem_length)) for t in tracks}
        for ident, (x, y) in list(self._last_seen.items()):
            if (ident in taken or ident in self._gone or ident in self.left or ident in self.rejected
                    or ident not in self._real or ident in self._same):
                continue
            if (ident in seen and seen[ident][0] > end + 0.01) or (ident not in seen and x > end - 0.03):
                at = seen.get(ident, (x, y))
                axis = axes.get(ident, self._axis_seen.get(ident, (math.nan, math.nan)))
                if any(_up_the_stem(at, axis, q, self._left_axis[o]) for o, q in self.left_xy.items()):
                    self._same.add(ident)  # another petiole of a cutting counted already (a leaf pair up its stem)
                    continue
                self.left_xy[ident] = at
                self._left_axis[ident] = axis
                for other in self._up_its_stem(ident):  # counted before it, yet of the same cutting: not another
                    self.rejected.pop(other, None)
                    self.left.pop(other, None)
                    self.left_xy.pop(other, None)
                    self._same.add(other)
                # A faint track is as often a leaf taken for a petiole as a cutting: it is no target, but it is not
                # counted as a cutting graded out.
                verdict = self.grader.final(ident)
                if verdict is not None and verdict != "faint":
                    self.rejected[ident] = verdict
                    log.info("cutting (track %d) rejected into the bin: %s", ident, verdict)
                    if ident not in self._announced:
                        self._announced.add(ident)
                        self.sink.cutting(now, {"track": ident, "outcome": "rejected", "reason": verdict})
                    continue
                why = verdict or self.targets.refused.get(ident, "not reached in time")
                self.left[ident] = why
                log.info("cutting (track %d) left the pick zone unstuck: %s", ident, why)
        self._last_seen = seen
        self._axis_seen = axes

    def _up_its_stem(self, ident: int) -> list[int]:
        """The tracks counted as they left that lie up the stem of track `ident`."""
        q, axis = self.left_xy[ident], self._left_axis[ident]
        return [o for o, p in self.left_xy.items() if o != ident and _up_the_stem(p, self._left_axis[o], q, axis)]

    def _announce(self, now: float, tracks: list[TrackState]) -> None:
        """Each new verdict into the recording (/cell/cutting, outcome rejected), with what it was judged on, so
        that a replay can judge the same frames by another rule."""
        for t in tracks:
            why = self.grader.verdict.get(t.ident)
            if why is None or t.ident in self._announced:
                continue
            self._announced.add(t.ident)
            self.sink.cutting(now, {"track": t.ident, "outcome": "rejected", "reason": why,
                                    "xy": t.xy.tolist(), "yaw": float(t.yaw), "stem_length": t.stem_length,
                                    "stem_length_sigma": t.stem_length_sigma, "confidence": t.confidence,
                                    "end_hits": t.end_hits, "straightness": t.straightness, "hits": t.hits})


def _up_the_stem(p: tuple[float, float], p_axis: tuple[float, float], q: tuple[float, float],
                 q_axis: tuple[float, float]) -> bool:
    """A petiole at p lies up the stem of the one at q (within SAME_STEM_LENGTH towards its tip, on its axis): of
    the same cutting, unless a cut end of its own was seen OTHER_END or more from q's (the next cutting of a
    row, lying on q's leaves: its cut end a gap, 8 cm or more, from q's). Axes: (yaw petiole → cut end, length
    to the cut end), NaN where unknown."""
    yaw, length = q_axis
    if not math.isfinite(yaw):
        return False
    d = np.array([math.cos(yaw), math.sin(yaw)])
    r = np.array(p) - np.array(q)
    if not (-SAME_STEM_LENGTH <= float(r @ d) <= 0.0 and abs(float(r[0] * d[1] - r[1] * d[0])) <= 0.006):
        return False
    p_yaw, p_length = p_axis
    if math.isfinite(p_yaw) and math.isfinite(p_length):
        if not math.isfinite(length):
            return False
        p_end = np.array(p) + p_length * np.array([math.cos(p_yaw), math.sin(p_yaw)])
        return float(np.linalg.norm(p_end - (np.array(q) + length * d))) <= OTHER_END
    return True
