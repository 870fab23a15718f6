"""Tracks of cuttings on the belt: a constant-velocity Kalman filter (filterpy) per cutting on (x, y),
yaw smoothed on the circle, association by the Hungarian method on gated Mahalanobis distances, birth,
confirmation after a few hits, deletion after misses, the belt's speed from the confirmed tracks, and
prediction of any track to a future time (where the cutting will be when the gripper arrives).

The cell runs the belt, so a track moves by its full-speed velocity times the belt's travel (app.perception.
belt): nothing while the belt stands, a known ramp as it starts and stops. Its velocity state is the belt's
full speed throughout, and a track stays as certain through a stop as the belt is still.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from filterpy.kalman import KalmanFilter
from scipy.optimize import linear_sum_assignment

from app.perception.belt import BeltTimeline
from app.perception.localize import CuttingObservation


@dataclass(frozen=True)
class TrackerConfig:
    belt_direction: tuple[float, float] = (1.0, 0.0)
    belt_speed_prior: float = 0.02  # m/s, the configured belt speed
    accel_sigma: float = 0.0001  # m/s²: a motor-driven belt runs at a steady speed (white acceleration)
    cross_sigma: float = 0.0001  # m/s²: cuttings hardly drift across the belt
    belt_speed_prior_sigma: float = 0.01  # m/s: how far the belt may run from its configured speed
    cross_speed_sigma: float = 0.002  # m/s: a newly seen cutting's drift across the belt
    belt_sigma_floor: float = 0.0003  # m/s: what the tracks cannot tell of one cutting against the belt
    belt_outlier: float = 0.01  # m/s off the median: not riding the belt
    gate_sigmas: float = 4.0
    gate_floor: float = 0.006  # m: never gate tighter than this
    gate_cap: float = 0.015  # m: nor wider: no cutting moves further between frames, a neighbour may lie this near
    confirm_hits: int = 3
    max_misses: int = 8
    yaw_window: int = 15  # frames of yaw kept per track
    yaw_inlier: float = 0.26  # rad (15°) from the samples' median: farther is a wrong pairing
    same_stem_length: float = 0.09  # m up the stem from a petiole where another petiole is of the same cutting
    stem_window: int = 25  # frames of petiole → cut end length kept per track
    stem_inlier: float = 0.0015  # m from the samples' median at least: farther is a stem end seen wrongly
    # s at full speed the cut end's sightings must span for their own motion to place it (else the track's velocity
    # moves them on): over less, a fifth of a millimetre in each says too little of its speed
    end_fit_travel: float = 0.5


@dataclass(frozen=True)
class TrackState:
    """A track at one time: position (m), velocity at the belt's full speed (m/s), yaw (rad, petiole → cut end;
    NaN unknown), covariance of (x, y, vx, vy)."""

    ident: int
    stamp: float
    xy: np.ndarray
    velocity: np.ndarray
    yaw: float
    yaw_sigma: float
    cov: np.ndarray
    hits: int
    misses: int
    confirmed: bool
    z: float
    stem_length: float  # petiole → cut end (m), from the paired stem-end detections; NaN until seen
    stem_length_sigma: float = math.inf  # its 1-σ (m)
    # What grading judges (app.cell.grading): the petiole's mean detection confidence, the frames with a cut end
    # paired, and the median share of the straight line petiole → cut end that was stem in them.
    confidence: float = math.nan
    end_hits: int = 0
    straightness: float = math.nan

    @property
    def position_sigma(self) -> float:
        """1-σ radius of the position (m): sqrt of the covariance's largest eigenvalue."""
        return float(math.sqrt(max(np.linalg.eigvalsh(self.cov[:2, :2]).max(), 0.0)))


@dataclass
class _Track:
    ident: int
    kf: KalmanFilter
    stamp: float
    yaw: float
    yaw_sigma: float
    z: float
    hits: int = 1
    misses: int = 0
    confirmed: bool = False
    stem_length: float = math.nan
    stem_length_sigma: float = math.inf
    stem_samples: list = field(default_factory=list)  # (length m, yaw rad, variance m²) per paired frame
    # Per paired frame: the cut end seen (m, base x-y), the belt's travel then (s at full speed) and the pair's yaw
    # (rad): where the cut end lies follows from them (cut_end)
    end_seen: list = field(default_factory=list)
    yaw_samples: list = field(default_factory=list)
    conf_sum: float = 0.0
    end_hits: int = 0
    straight_samples: list = field(default_factory=list)
    retired: bool = False  # its cutting is in the gripper: no target, and gone at its first miss


def _robust_length(samples: list[tuple[float, float, float]], yaw: float, yaw_inlier: float,
                   floor: float) -> tuple[float, float]:
    """The petiole → cut end length (m) and its 1-σ from the frames' samples: those whose direction agrees with
    the track's yaw (a stem end of a neighbour, or a leaf's tip taken for one, points elsewhere), then those
    near their median; the inverse-variance mean of what is left, no surer than the samples' own spread says."""
    s = [x for x in samples if not math.isfinite(yaw) or abs(math.remainder(x[1] - yaw, math.tau)) <= yaw_inlier]
    if not s:
        return math.nan, math.inf
    a = np.array([x[0] for x in s])
    var = np.array([x[2] for x in s])
    med = float(np.median(a))
    mad = 1.4826 * float(np.median(np.abs(a - med)))
    keep = np.abs(a - med) <= max(3.0 * mad, floor)
    a, var = a[keep], var[keep]
    w = 1.0 / var
    mean = float(w @ a / w.sum())
    spread = float(np.std(a)) / math.sqrt(len(a)) if len(a) > 1 else math.inf
    return mean, max(math.sqrt(1.0 / float(w.sum())), spread)


def _moving_point(travel: np.ndarray, xy: np.ndarray, velocity: np.ndarray, min_span: float) -> np.ndarray:
    """Where a point riding the belt lies at travel 0, from its sightings `xy` (m) at `travel` (s at full speed,
    before 0 negative): least median of squares, then least squares. Of the lines through two sightings, the one
    the sightings lie nearest in the median gives their scatter; those within 2.5 times it are the point (another
    stem's end, or the cut end seen under a leaf for a while, lie off it), and the line through them says where it
    is. Where they span less than `min_span` of travel, their median moved on at `velocity` (m/s)."""
    n = len(travel)
    i, j = np.triu_indices(n, 1)
    apart = np.abs(travel[j] - travel[i]) >= 0.25 * min_span
    if n >= 4 and float(np.ptp(travel)) >= min_span and apart.any():
        i, j = i[apart], j[apart]
        slope = (xy[j] - xy[i]) / (travel[j] - travel[i])[:, None]
        at0 = xy[i] - slope * travel[i][:, None]
        off = np.linalg.norm(xy[None] - at0[:, None] - travel[None, :, None] * slope[:, None], axis=2)
        med = np.median(off, axis=1)
        k = int(np.argmin(med))
        keep = off[k] <= 2.5 * 1.4826 * (1.0 + 5.0 / (n - 2)) * max(float(med[k]), 1e-5)
        if keep.sum() >= 3 and float(np.ptp(travel[keep])) >= min_span:
            a = np.column_stack([np.ones(int(keep.sum())), travel[keep]])
            return np.linalg.lstsq(a, xy[keep], rcond=None)[0][0]
    return np.median(xy - velocity * travel[:, None], axis=0)


def _robust_yaw(samples: list[float], frame_sigma: float, inlier: float) -> tuple[float, float]:
    """Circular mean of the samples near their circular median, and its 1-σ (rad)."""
    a = np.asarray(samples)
    # The circular median: the sample with the least summed angular distance to the others.
    d = np.abs(np.angle(np.exp(1j * (a[:, None] - a[None, :]))))
    med = a[int(np.argmin(d.sum(axis=1)))]
    dev = np.angle(np.exp(1j * (a - med)))
    near = a[np.abs(dev) <= inlier]
    mean = float(np.angle(np.exp(1j * near).mean()))
    if len(near) < 0.75 * len(a):  # the frames disagree: which stem end is this petiole's is not settled yet
        return mean, math.pi
    spread = float(np.std(dev[np.abs(dev) <= inlier])) if len(near) > 1 else frame_sigma
    return mean, max(frame_sigma, spread) / math.sqrt(len(near))


class Tracker:
    """State where the world has state: the tracks. Feed it each frame's observations with `update`."""

    def __init__(self, cfg: TrackerConfig | None = None, belt: BeltTimeline | None = None) -> None:
        """belt: the belt's commands as the cell sends them (shared with the cycle); a belt always running
        where None."""
        self.cfg = cfg or TrackerConfig()
        self.belt = belt if belt is not None else BeltTimeline(0.0, running=True)
        self._tracks: list[_Track] = []
        self._next = 1
        self._stamp: float | None = None
        self._travelled = 0.0  # s at full speed the belt has run since the first frame (cut_end)
        # Tracks disturbed by the jaws, by ident: when the jaws met the stem and how well the position is known then
        self._disturbed: dict[int, tuple[float, float]] = {}

    def _new_filter(self, obs: CuttingObservation) -> KalmanFilter:
        """A new cutting starts at the belt's velocity with the belt's uncertainty: it lies on the belt, and
        the belt's velocity is known far better from the long tracks than a young track's own few frames
        could tell it. That is what makes a track predictable soon after it is born."""
        kf = KalmanFilter(dim_x=4, dim_z=2)
        kf.H = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0]])
        v0, cov_v = self.belt_velocity()
        kf.x = np.array([obs.petiole.xyz[0], obs.petiole.xyz[1], v0[0], v0[1]])
        kf.P = np.zeros((4, 4))
        kf.P[:2, :2] = obs.petiole.cov[:2, :2]
        kf.P[2:, 2:] = cov_v
        return kf

    def _predict(self, kf: KalmanFilter, t0: float, t1: float, belt: BeltTimeline | None = None) -> None:
        """kf from t0 to t1: moved by the belt's travel (s at full speed) between them, its uncertainty grown
        with that travel (a standing belt carries nothing, and nothing drifts)."""
        dt = (belt or self.belt).travel(t0, t1) if t1 > t0 else 0.0
        if dt <= 0:
            return
        kf.F = np.array([[1, 0, dt, 0], [0, 1, 0, dt], [0, 0, 1, 0], [0, 0, 0, 1.0]])
        # White acceleration, larger along the belt than across it.
        d = np.array(self.cfg.belt_direction, dtype=float)
        d /= np.linalg.norm(d)
        n = np.array([-d[1], d[0]])
        acc = self.cfg.accel_sigma**2 * np.outer(d, d) + self.cfg.cross_sigma**2 * np.outer(n, n)
        g = np.array([[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt**2]])
        kf.Q = np.kron(g, acc)  # state order (x, y, vx, vy): blocks of (position, velocity)
        kf.predict()

    def belt_velocity(self) -> tuple[np.ndarray, np.ndarray]:
        """The belt's velocity (m/s, base x-y) and its covariance: the inverse-variance mean of the confirmed
        tracks' velocities (a track far off the median, e.g. one in the gripper, left out); until there are
        some, the configured speed along the belt, loosely."""
        d = np.array(self.cfg.belt_direction, dtype=float)
        d /= np.linalg.norm(d)
        n = np.array([-d[1], d[0]])
        floor = self.cfg.belt_sigma_floor**2 * np.eye(2)
        ts = [t for t in self._tracks if t.confirmed and not t.retired and t.hits >= self.cfg.confirm_hits + 2]
        if not ts:
            s_along, s_cross = self.cfg.belt_speed_prior_sigma, self.cfg.cross_speed_sigma
            return d * self.cfg.belt_speed_prior, s_along**2 * np.outer(d, d) + s_cross**2 * np.outer(n, n)
        vs = np.array([t.kf.x[2:] for t in ts])
        med = np.median(vs, axis=0)
        info, acc = np.zeros((2, 2)), np.zeros(2)
        for t, v in zip(ts, vs, strict=True):
            if np.linalg.norm(v - med) > self.cfg.belt_outlier:
                continue
            w = np.linalg.inv(t.kf.P[2:, 2:] + floor)
            info += w
            acc += w @ v
        cov = np.linalg.inv(info)
        return cov @ acc, cov + floor

    def belt_speed(self) -> float:
        """Speed along the belt (m/s)."""
        d = np.array(self.cfg.belt_direction, dtype=float)
        return float(self.belt_velocity()[0] @ (d / np.linalg.norm(d)))

    def update(self, observations: list[CuttingObservation], stamp: float) -> list[TrackState]:
        """Advance every track to `stamp`, associate, correct, give birth and delete. Returns all tracks."""
        for t in self._tracks:
            self._predict(t.kf, t.stamp, stamp)
            t.stamp = stamp
        if self._stamp is not None and stamp > self._stamp:
            self._travelled += self.belt.travel(self._stamp, stamp)
        self._stamp = stamp
        self.belt.forget_before(stamp)  # every track is at stamp now
        n_t, n_o = len(self._tracks), len(observations)
        matched_t, matched_o = set(), set()
        if n_t and n_o:
            cost = np.full((n_t, n_o), 1e9)
            for i, t in enumerate(self._tracks):
                s = t.kf.P[:2, :2]
                for j, o in enumerate(observations):
                    s_tot = s + o.petiole.cov[:2, :2]
                    r = o.petiole.xyz[:2] - t.kf.x[:2]
                    m2 = float(r @ np.linalg.solve(s_tot, r))
                    d = float(np.linalg.norm(r))
                    if (m2 <= self.cfg.gate_sigmas**2 or d <= self.cfg.gate_floor) and d <= self.cfg.gate_cap:
                        cost[i, j] = m2
            rows, cols = linear_sum_assignment(cost)
            for i, j in zip(rows, cols, strict=True):
                if cost[i, j] < 1e9:
                    self._correct(self._tracks[i], observations[j])
                    matched_t.add(i)
                    matched_o.add(j)
        for i, t in enumerate(self._tracks):
            if i not in matched_t:
                t.misses += 1
        self._tracks = [t for t in self._tracks if t.misses <= self.cfg.max_misses and not (t.retired and t.misses)]
        for j, o in enumerate(observations):
            if j not in matched_o:
                self._tracks.append(_Track(self._next, self._new_filter(o), stamp, o.yaw, o.yaw_sigma,
                                           float(o.petiole.xyz[2]),
                                           yaw_samples=[o.yaw] if math.isfinite(o.yaw) else [],
                                           conf_sum=o.petiole.conf, end_hits=int(o.stem_end is not None),
                                           straight_samples=[o.straightness] if math.isfinite(o.straightness)
                                           else []))
                self._next += 1
        # A frame taken before the jaws met a disturbed track's stem shows the cutting where it lay, not where they
        # left it: the disturbance stands until frames from after it come.
        for ident, (at, sigma) in list(self._disturbed.items()):
            if stamp < at:
                self._unsettle(ident, sigma)
            else:
                del self._disturbed[ident]
        return self.tracks()

    def _correct(self, t: _Track, o: CuttingObservation) -> None:
        t.kf.update(o.petiole.xyz[:2], R=o.petiole.cov[:2, :2])
        t.hits += 1
        t.misses = 0
        t.confirmed = t.confirmed or t.hits >= self.cfg.confirm_hits
        t.z = 0.8 * t.z + 0.2 * float(o.petiole.xyz[2])
        t.conf_sum += o.petiole.conf
        if math.isfinite(o.straightness):
            t.straight_samples.append(o.straightness)
            del t.straight_samples[: -self.cfg.stem_window]
        if math.isfinite(o.yaw):
            # The yaw of the recent frames, robustly: one stem end paired wrongly (a neighbour's, a leaf taken
            # for one) turns a single frame's yaw by tens of degrees, and the jaws tolerate far less.
            t.yaw_samples.append(o.yaw)
            del t.yaw_samples[: -self.cfg.yaw_window]
            t.yaw, t.yaw_sigma = _robust_yaw(t.yaw_samples, o.yaw_sigma, self.cfg.yaw_inlier)
        if o.stem_end is not None:
            t.end_hits += 1
            r = o.stem_end.xyz[:2] - o.petiole.xyz[:2]
            length = float(np.linalg.norm(r))
            d = r / max(length, 1e-9)
            var = float(d @ (o.petiole.cov[:2, :2] + o.stem_end.cov[:2, :2]) @ d)
            t.stem_samples.append((length, math.atan2(d[1], d[0]), var))
            del t.stem_samples[: -self.cfg.stem_window]
            t.end_seen.append((o.stem_end.xyz[:2].copy(), self._travelled, math.atan2(d[1], d[0])))
            del t.end_seen[: -self.cfg.stem_window]
            t.stem_length, t.stem_length_sigma = _robust_length(t.stem_samples, t.yaw, self.cfg.yaw_inlier,
                                                                self.cfg.stem_inlier)

    def _state(self, t: _Track, kf_x: np.ndarray, cov: np.ndarray, stamp: float) -> TrackState:
        return TrackState(t.ident, stamp, kf_x[:2].copy(), kf_x[2:].copy(), t.yaw, t.yaw_sigma, cov.copy(),
                          t.hits, t.misses, t.confirmed, t.z, t.stem_length, t.stem_length_sigma,
                          t.conf_sum / t.hits if t.hits else math.nan, t.end_hits,
                          float(np.median(t.straight_samples)) if t.straight_samples else math.nan)

    def tracks(self) -> list[TrackState]:
        return [self._state(t, t.kf.x, t.kf.P, t.stamp) for t in self._tracks if not t.retired]

    def retire(self, ident: int) -> list[int]:
        """The gripper took track `ident`'s cutting. The track no longer shows, but it keeps what is seen of
        the cutting as it rises with the jaws (no new track is born on it) until a frame misses it; what is
        seen where it lay after that is a new cutting, not this one come back. Returns the tracks retired (it,
        and any other petiole of its cutting)."""
        gone = [t for t in self._tracks if t.ident == ident]
        out = [t.ident for t in gone]
        for t in gone:
            t.retired = True
            if not math.isfinite(t.yaw):
                continue
            # Another petiole of this cutting (a leaf pair further up its stem) rises with it: gone too.
            d = np.array([math.cos(t.yaw), math.sin(t.yaw)])  # towards the cut end
            for u in self._tracks:
                r = u.kf.x[:2] - t.kf.x[:2]
                along, across = float(r @ d), float(r[0] * d[1] - r[1] * d[0])
                if u is not t and -self.cfg.same_stem_length <= along <= 0.0 and abs(across) <= self.cfg.gate_floor:
                    u.retired = True
                    out.append(u.ident)
        return out

    def disturb(self, ident: int, at: float = -math.inf, sigma: float = 0.01) -> None:
        """The jaws closed beside track `ident`'s cutting at `at` and may have pushed or turned it: its position
        is known no better than `sigma` (m), and its yaw not at all, until frames from after `at` tell them again
        (a frame taken before, and processed after this call, changes nothing). The track keeps its identity (the
        gate widens with the covariance, up to gate_cap) and is no target until confirmed afresh by new frames,
        the jaws gone. A track born near it since the jaws closed is the pushed cutting seen early, and goes."""
        self._unsettle(ident, sigma)
        if self._stamp is None or self._stamp < at:
            self._disturbed[ident] = (at, sigma)

    def _unsettle(self, ident: int, sigma: float) -> None:
        for t in self._tracks:
            if t.ident == ident and not t.retired:
                p = t.kf.P[:2, :2]
                t.kf.P[:2, :2] = p + max(0.0, sigma**2 - float(np.linalg.eigvalsh(p).min())) * np.eye(2)
                t.yaw, t.yaw_sigma, t.yaw_samples = math.nan, math.pi, []
                t.hits, t.confirmed, t.conf_sum = 0, False, 0.0
                self._tracks = [u for u in self._tracks if u is t or u.confirmed
                                or np.linalg.norm(u.kf.x[:2] - t.kf.x[:2]) > self.cfg.gate_cap]
                return

    def cut_end(self, ident: int, stamp: float) -> np.ndarray | None:
        """Where track `ident`'s cut end lies at `stamp` (base x, y; m), from each cut end seen in the frames whose
        pairing agrees with the track's yaw: a line through them against the belt's travel, the sightings off it
        by more than the rest left out (`_moving_point`). None where no such frame or no such track. The cut end
        is found to a fraction of a millimetre in a frame, the petiole (under leaves, a box centre) less well: so
        the cut end is placed by its own motion, neither the petiole's place nor its velocity enter."""
        for t in self._tracks:
            if t.ident != ident or not math.isfinite(t.yaw):
                continue
            now = self._travelled + (self.belt.travel(self._stamp, stamp) if self._stamp is not None else 0.0)
            seen = [(xy, at) for xy, at, a in t.end_seen
                    if abs(math.remainder(a - t.yaw, math.tau)) <= self.cfg.yaw_inlier]
            if not seen:
                return None
            travel = np.array([at - now for _, at in seen])
            return _moving_point(travel, np.array([xy for xy, _ in seen]), t.kf.x[2:4], self.cfg.end_fit_travel)
        return None

    def predict(self, ident: int, stamp: float, belt: BeltTimeline | None = None) -> TrackState:
        """Where track `ident` will be at `stamp` (its covariance grown accordingly), the belt run as its
        timeline says (or as `belt`, a timeline with commands of its own); KeyError if unknown."""
        for t in self._tracks:
            if t.ident == ident and not t.retired:
                kf = KalmanFilter(dim_x=4, dim_z=2)
                kf.x, kf.P = t.kf.x.copy(), t.kf.P.copy()
                self._predict(kf, t.stamp, stamp, belt)
                return self._state(t, kf.x, kf.P, stamp)
        raise KeyError(f"no track {ident}")
