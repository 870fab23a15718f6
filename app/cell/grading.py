"""Grading: which cuttings the cell sticks. A cutting out of spec is no target; it rides off the belt's end (the
reject bin) and the report says why.

Each criterion is judged from what the tracks hold over their frames, only once they hold enough to judge it:
a cutting that is merely uncertain is not rejected while frames can still make it certain. A verdict is the
track's for good (`Grader.verdict`), so a cutting judged tangled stays rejected when its partner is taken; a
missing cut end and a faint petiole (WAITING) only hold the track back until frames show otherwise, and are its
verdict only as it leaves the pick zone.

The criteria ([grading] in cell.toml; each one off where its key says so):
- length: the petiole → cut end length outside `length_range`. Below 32 mm the petiole (and the lowest leaves
  with it) would sit within 2 mm of the medium at the deepest allowed depth (30 mm); above 48 mm more than 18 mm
  of bare stem stands above it at the shallowest (25 mm) and the cutting leans. The twin's fit cuttings lie in
  this range (40 ± 3 mm); a grower tunes it to the variety from a replay's lengths.
- no cut end: a track seen `judge_frames` times with no stem end paired with its petiole in any of them (a
  cutting broken off short, a cut end under another cutting).
- crossed: another cutting's stem lies within `touch` of this one's where the jaws hold it (the petiole ± half
  the jaws' length): which stem they would hold is ambiguous; or it crosses this one's stem between petiole
  and cut end, lying on it. A tip lying beside another's cut end, as cuttings laid in a row do, is neither.
- bent: along the straight line from the petiole to the cut end less than `min_straight` of the profile is stem
  (app.perception.refine.straightness): a stem kinked or broken between them, so the cut end would not go
  where the length says.
- faint: the petiole's detections averaged less than `min_confidence` over the track: what was seen may be a
  leaf, not a petiole.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from app.cell.values import CycleConfig, GripperConfig
from app.config import CellConfig, ConfigError
from app.perception.tracker import TrackState

REASONS = ("too short", "too long", "no cut end", "crossed", "bent", "faint")
# Reasons a later frame may take back (a cut end seen at last, a petiole seen clearly): a track is no target while
# they hold, and rejected for them only as it leaves the pick zone.
WAITING = ("no cut end", "faint")


@dataclass(frozen=True)
class GradingConfig:
    enabled: bool = True
    length_range: tuple[float, float] | None = (0.032, 0.048)  # m, petiole → cut end; None: not judged
    require_cut_end: bool = True
    touch: float | None = 0.008  # m between stem axes at the jaws (6.4 mm stems, 1.6 mm to spare); None: not judged
    min_straight: float | None = 0.85  # share of the petiole → cut end line that is stem; None: not judged
    min_confidence: float | None = 0.3  # the petiole's mean detection confidence; None: not judged
    judge_frames: int = 6  # frames of a track before it is judged on what they did not show (no cut end, bent)
    # m of stem and leaves above the petiole another cutting is taken to have where it crosses this one: the
    # paper's cuttings are 16 cm in all with the petiole about 4 cm from the cut end
    stem_above: float = 0.12

    @classmethod
    def from_config(cls, cfg: CellConfig) -> GradingConfig:
        """The [grading] table: `enabled`, `length_range` ([lo, hi] m), `require_cut_end`, `touch` (m),
        `min_straight` (0–1), `min_confidence` (0–1), `judge_frames`; a criterion whose key is false is off."""
        if "grading" not in cfg.tables:
            return cls()
        r = cfg.section("grading")
        kw: dict = {}
        if r.has("enabled"):
            kw["enabled"] = r.boolean("enabled")
        if r.has("require_cut_end"):
            kw["require_cut_end"] = r.boolean("require_cut_end")
        if r.has("length_range"):
            if r.table["length_range"] is False:
                kw["length_range"] = None
            else:
                lo, hi = r.interval("length_range")
                if lo <= 0:
                    raise ConfigError(cfg.path, "grading.length_range", "[low, high] in m, 0 < low < high (false: "
                                      "not judged)", [lo, hi])
                kw["length_range"] = (lo, hi)
        for key in ("touch", "min_straight", "min_confidence"):
            if r.has(key):
                if r.table[key] is False:
                    kw[key] = None
                    continue
                v = r.number(key, positive=True)
                if key != "touch" and v > 1:
                    raise ConfigError(cfg.path, f"grading.{key}", "a share, 0 to 1 (false: not judged)", v)
                kw[key] = v
        if r.has("judge_frames"):
            kw["judge_frames"] = r.integer("judge_frames", minimum=1)
        return cls(**kw)


def _segment_distance(a0: np.ndarray, a1: np.ndarray, b0: np.ndarray, b1: np.ndarray) -> float:
    """Least distance between the 2-D segments a0–a1 and b0–b1."""
    def point(p: np.ndarray, s0: np.ndarray, s1: np.ndarray) -> float:
        d = s1 - s0
        t = float(np.clip((p - s0) @ d / max(float(d @ d), 1e-18), 0.0, 1.0))
        return float(np.linalg.norm(p - (s0 + t * d)))

    r, s = a1 - a0, b1 - b0
    den = float(r[0] * s[1] - r[1] * s[0])
    if abs(den) > 1e-18:
        q = b0 - a0
        t, u = float(q[0] * s[1] - q[1] * s[0]) / den, float(q[0] * r[1] - q[1] * r[0]) / den
        if 0.0 <= t <= 1.0 and 0.0 <= u <= 1.0:
            return 0.0
    return min(point(a0, b0, b1), point(a1, b0, b1), point(b0, a0, a1), point(b1, a0, a1))


JAWS = GripperConfig()  # the [gripper] defaults


class Grader:
    """The verdicts on the tracks: judge(track, tracks) each time the cycle looks for a target."""

    def __init__(self, cfg: GradingConfig, gripper: GripperConfig = JAWS,
                 max_length_sigma: float = CycleConfig.max_length_sigma) -> None:
        """gripper: where the jaws hold (half their length past the petiole, either way); max_length_sigma: the
        length is judged against the range once it is known this well, as the target choice asks."""
        self.cfg, self.gripper, self.max_length_sigma = cfg, gripper, max_length_sigma
        self.verdict: dict[int, str] = {}  # per track, why it was rejected: for good
        self.pending: dict[int, str] = {}  # per track, what its frames show so far that more frames may change

    def judge(self, t: TrackState, tracks: list[TrackState]) -> str | None:
        """Why track t is out of spec, or None: in spec, or not yet known to be out of it."""
        if t.ident in self.verdict:
            return self.verdict[t.ident]
        c = self.cfg
        if not c.enabled or not t.confirmed:
            return None
        why = None
        seen_ends = math.isfinite(t.yaw) and t.end_hits >= c.judge_frames
        # Crossed first: another cutting over this one's stem also spoils what is seen of it (its length, its
        # straightness, the petiole's confidence), and the reason is the crossing.
        if seen_ends and c.touch is not None and self._crossed(t, tracks):
            why = "crossed"
        elif t.hits >= c.judge_frames and c.min_confidence is not None and t.confidence < c.min_confidence:
            why = "faint"
        elif t.hits >= c.judge_frames and c.require_cut_end and t.end_hits == 0:
            why = "no cut end"
        elif seen_ends and c.min_straight is not None and math.isfinite(t.straightness) \
                and t.straightness < c.min_straight:
            why = "bent"
        elif (c.length_range is not None and math.isfinite(t.stem_length)
              and t.stem_length_sigma <= self.max_length_sigma):
            lo, hi = c.length_range
            why = "too short" if t.stem_length < lo else "too long" if t.stem_length > hi else None
        if why in WAITING:  # frames may yet show it: no target for now, judged for good only as it leaves
            self.pending[t.ident] = why
        else:
            self.pending.pop(t.ident, None)
            if why is not None:
                self.verdict[t.ident] = why
        return why

    def final(self, ident: int) -> str | None:
        """The verdict on a track leaving the pick zone: its own, or what its frames had shown by then."""
        return self.verdict.get(ident) or self.pending.get(ident)

    def _crossed(self, t: TrackState, tracks: list[TrackState]) -> bool:
        c = self.cfg
        d = np.array([math.cos(t.yaw), math.sin(t.yaw)])  # petiole → cut end
        length = t.stem_length if math.isfinite(t.stem_length) else 0.04
        a1 = t.xy + length * d
        reach = self.gripper.half_length
        j0, j1 = t.xy - reach * d, t.xy + reach * d  # where the jaws hold
        for u in tracks:
            if u.ident == t.ident:
                continue
            # Another petiole of this same cutting (a leaf pair up its stem, a node seen twice): on its axis and,
            # where its yaw is known, along it.
            r = u.xy - t.xy
            # ... or a petiole seen on this one's own stem below its petiole (a node the detector imagined there, on a
            # stem bent or not: paired with the same cut end)
            if _segment_distance(u.xy, u.xy, t.xy, a1) <= SAME_STEM:
                continue
            if math.isfinite(u.yaw) and math.isfinite(u.stem_length) and np.linalg.norm(
                    u.xy + u.stem_length * np.array([math.cos(u.yaw), math.sin(u.yaw)]) - a1) <= SAME_END:
                continue
            # ... or a node up this one's stem with no cut end of its own. One beyond this one's cut end, or with a
            # cut end of its own (not this one's), is another cutting: the next in a row, its leaves over this petiole.
            if float(r @ d) < 0.0 and not math.isfinite(u.stem_length) and abs(
                    float(r[0] * d[1] - r[1] * d[0])) <= SAME_STEM and (
                    not math.isfinite(u.yaw) or abs(math.remainder(u.yaw - t.yaw, math.tau)) <= SAME_YAW):
                continue
            if math.isfinite(u.yaw):
                e = np.array([math.cos(u.yaw), math.sin(u.yaw)])
                ul = u.stem_length if math.isfinite(u.stem_length) else 0.04
                b0, b1 = u.xy - c.stem_above * e, u.xy + ul * e
            else:
                b0 = b1 = u.xy  # its stem's direction unknown: its petiole alone
            if _segment_distance(j0, j1, b0, b1) <= c.touch or _segment_distance(t.xy, a1, b0, b1) <= CROSSING:
                return True
        return False


CROSSING = 0.001  # m: stem axes this near cross (one lies on the other)
SAME_STEM = 0.004  # m across this one's axis: a petiole there is on its stem
SAME_YAW = math.radians(20)
SAME_END = 0.005  # m: two petioles paired with cut ends this near share the stem
