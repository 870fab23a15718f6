"""The world on the belt, on simulated time: a feeder lays cuttings, the belt carries them, the gripper
takes one or misses, the tray's medium takes it at some depth and angle. The world knows the truth; the
cell sees only frames, feedback and inputs.

Gripper (MHZ2-16): the jaws close on the stem if the petiole lies within the jaws' margin across the stem
(opening 12.5 mm − stem 6.4 mm: about 3 mm a side) and within half the jaw length along it, with the jaws
turned less than the tolerance to the stem; otherwise the cutting is missed. The grip force (30–36 N) crushes
the stem where it exceeds the stem's shear limit load (Table 1: 60.4 N mean; a spread makes weak stems), and
jaws that close on the roots (grasp too near the cut end) damage them. Now and then a finger catches a leaf
as the jaws close and pushes the cutting aside instead (`nudge_probability`): the jaws close on nothing and
the cutting lies a few millimetres from where it was.

Insertion: the cut end goes where the tool puts it, plus the medium's give (coir : perlite, 1 mm) and the
push's spread; depth is measured below the tray surface, inclination between the stem and the surface.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, replace

import numpy as np

from app.config import CellConfig
from app.perception.belt import BeltTimeline
from app.sim import cuttings, scenes
from app.sim.cuttings import Placed

log = logging.getLogger("sim")


@dataclass(frozen=True)
class WorldConfig:
    belt_speed: float = 0.02  # m/s at full speed, while its valve is on
    belt_ramp_s: float = 0.2  # s from standing to full speed and back (the cell assumes [layout.belt] ramp_s)
    # Ordered (singulated): m of clear belt between one cutting's extent (leaves included) and the next's, drawn
    # uniformly; a worker or a vibrating singulator lays each along the belt as it runs, none while it stands.
    feed_clear: tuple[float, float] | None = (0.02, 0.08)
    # Disordered (tipped out of a crate), or ordered with no clear belt asked for (feed_clear None: laid head to
    # tail as fast as the belt takes them): m from one cutting's petiole to the next's, drawn uniformly.
    feed_gap: tuple[float, float] = (0.08, 0.16)
    feed_x: float = -0.30  # where the feeder lays them (base x of the petiole), upstream of the camera's view
    belt_y: float = 0.32
    disordered: bool = False
    # The jaws as they are (the twin's truth, beside the cell's own assumption of them, [gripper]):
    jaw_margin: float = 0.003  # m, each side of the stem
    jaw_half_length: float = 0.008  # m, along the stem
    jaw_yaw_tolerance: float = math.radians(20)
    # s from the valve's switch to the jaws meeting the stem (MHZ2-16 at 0.5 MPa: SMC gives 0.1 s; the cell assumes
    # [motion] close_s)
    jaw_close_s: float = 0.10
    grip_force: tuple[float, float] = (30.0, 36.0)
    shear_limit: tuple[float, float] = (60.4, 6.0)  # N, mean and spread of the stems' limit load
    medium_sigma: float = 0.001  # m
    incline_sigma: float = math.radians(1.5)
    drop_probability: float = 0.002  # a cutting slipping from closed jaws during the transfer
    nudge_probability: float = 0.0  # a cutting pushed aside by the closing jaws, which then hold nothing
    nudge: tuple[float, float] = (0.004, 0.010)  # m across the stem, the push's range
    end_x: float = 0.45  # cuttings past this fall off the belt's end
    # s: with the belt stopped (speed 0), a person lays the next cutting in the pick zone this long after the
    # arm took the last one
    restock_s: float = 1.0
    # s: ... and takes away one the arm has left lying this long (counted as passed unpicked)
    abandon_s: float = 20.0
    # Share of the feed that is unfit, drawn evenly among UNFIT: too short or too long between petiole and cut
    # end, broken between them, or a crossed pair (two laid across each other, their lower stems crossing).
    unfit: float = 0.0
    variety: cuttings.Variety = cuttings.PAPER


UNFIT = ("short", "long", "broken", "crossed")
# m: two stems' axes nearer than their half widths and this are touching (the twin's truth of "crossed")
TOUCH_MARGIN = 0.0015
REACH = 0.008  # m each side of the petiole the jaws hold: a stem touching there is in the jaws' way
CROSSING = 0.001  # m: stem axes this near cross, one lying on the other


@dataclass
class Held:
    placed: Placed
    along: float  # where along the stem the jaws hold, from the petiole (m, + towards the tip)
    across: float
    damaged: bool


@dataclass
class World:
    cfg: CellConfig
    wc: WorldConfig
    rng: np.random.Generator
    t: float = 0.0
    on_belt: list[Placed] = field(default_factory=list)
    fed: int = 0
    lays: int = 0  # times the feeder laid: a crossed pair is two cuttings laid at once, one gap behind the last
    fell: set[int] = field(default_factory=set)  # idents of the cuttings that left the belt unstuck
    belt: BeltTimeline | None = None  # the belt as it moves (its valve's commands, its ramp); stopped at first
    belt_pos: float = 0.0  # m the belt has moved
    _next_lay_pos: float = 0.0  # belt_pos at which the pending lay goes down
    _pending: list[Placed] = field(default_factory=list)  # the next lay, drawn, at the feeder
    _rear: float = math.inf  # ordered: the last lay's upstream edge, on the belt (base x less belt_pos)
    _first_lay_pos: float | None = None  # belt_pos at the first and the last lay (the feed's pace)
    _last_lay_pos: float = 0.0
    _feed_left: int = 0
    _empty_since: float | None = None
    _laid_at: float = 0.0
    # The truth of grading: per cutting ident, why it is unfit (UNFIT), for those that are.
    unfit: dict[int, str] = field(default_factory=dict)
    laid_unfit: set[int] = field(default_factory=set)  # of those, the ones the feeder laid so (its unfit share)

    def __post_init__(self) -> None:
        if self.belt is None:
            self.belt = BeltTimeline(self.wc.belt_ramp_s, running=False)

    def feed(self, n: int) -> None:
        """Ask the feeder for n more cuttings, laid one gap behind the last as the belt moves."""
        self._feed_left += n

    def set_belt(self, t: float, running: bool) -> None:
        """The belt's valve switched at t."""
        self.advance(t)
        self.belt.command(t, running)
        self.belt.forget_before(t)

    def prefill(self, until_x: float) -> None:
        """Lay cuttings as if the line had been running: the feeder's spacing, the most downstream petiole at
        until_x. A stopped belt gets one, in the pick zone, whatever until_x."""
        if self.wc.belt_speed <= 0:  # a stopped belt: the first cutting is laid in the pick zone
            self._feed_left += 1
            self._lay(self.t, in_zone=True)
            return
        while True:
            self._draw()
            step = max(0.0, self._next_lay_pos - self.belt_pos)
            lead = max((p.petiole(0.0)[0] for p in self.on_belt), default=-math.inf)
            if lead + step > until_x:
                break
            self._shift(step)
            self._feed_left += len(self._pending)
            self._lay(self.t)

    def _shift(self, dx: float) -> None:
        self.on_belt = [Placed(p.cutting, p.x + dx, p.y, p.heading, p.lift, p.ident) for p in self.on_belt]
        self.belt_pos += dx

    def advance(self, t: float) -> None:
        """Move the belt to time t, as its valve says, feeding by spacing; cuttings past the belt's end fall off.
        A belt with no speed gets its cuttings by hand, one at a time in the pick zone, once the last one has
        been taken."""
        if self.wc.belt_speed <= 0:
            if self.on_belt and t - self._laid_at >= self.wc.abandon_s:
                self.fell.update(p.ident for p in self.on_belt)
                self.on_belt = []
            if self.on_belt or not self._feed_left:
                self._empty_since = None
            elif self._empty_since is None:
                self._empty_since = t
            elif t - self._empty_since >= self.wc.restock_s:
                self._lay(t, in_zone=True)
                self._empty_since = None
            self.t = t
            return
        dx = self.wc.belt_speed * self.belt.travel(self.t, t) if t > self.t else 0.0
        if dx > 0:
            self._shift(dx)
        while self._feed_left:
            self._draw()
            if self._next_lay_pos > self.belt_pos:
                break
            self._lay(t, behind=self.belt_pos - self._next_lay_pos)
        self.t = max(self.t, t)
        keep = [p for p in self.on_belt if p.petiole(0.0)[0] < self.wc.end_x]
        self.fell.update(p.ident for p in self.on_belt if p.petiole(0.0)[0] >= self.wc.end_x)
        self.on_belt = keep

    def _draw(self) -> None:
        """The next lay drawn, at the feeder, and when it goes down: ordered, once the last lay's upstream edge
        is a clear gap past its downstream edge; disordered, a petiole gap behind the last lay's."""
        if self._pending:
            return
        wc = self.wc
        kind = UNFIT[int(self.rng.integers(len(UNFIT)))] if wc.unfit > 0 and self.rng.random() < wc.unfit else ""
        (p,) = scenes.scene(self.rng, (wc.feed_x, wc.belt_y), (0.01, 0.02 if not wc.disordered else 0.05),
                            wc.disordered, count=1, first_ident=self.fed, unfit="" if kind == "crossed" else kind,
                            variety=wc.variety)
        self._pending = [p] if kind != "crossed" else [p, self._across(p, self.fed + 1)]
        if self.lays == 0:
            self._next_lay_pos = self.belt_pos
        elif wc.disordered or wc.feed_clear is None:
            self._next_lay_pos = self._last_lay_pos + float(self.rng.uniform(*wc.feed_gap))
        else:
            front = max(extent_x(q)[1] for q in self._pending)
            self._next_lay_pos = front + float(self.rng.uniform(*wc.feed_clear)) - self._rear

    def _lay(self, when: float, in_zone: bool = False, behind: float = 0.0) -> None:
        """The pending lay put down at the feeder (in the pick zone by hand), carried `behind` m on since."""
        if in_zone:
            (p,) = scenes.scene(self.rng, (0.5 * sum(self.cfg.belt.pick_x), self.wc.belt_y), (0.01, 0.02),
                                self.wc.disordered, count=1, first_ident=self.fed, variety=self.wc.variety)
            pending = [p]
        else:
            self._draw()
            pending, self._pending = self._pending, []
        laid = [Placed(p.cutting, p.x + behind, p.y, p.heading, p.lift, p.ident) for p in pending]
        for q in laid:
            self._touching(q)
            if q.cutting.unfit:
                self.unfit[q.ident] = q.cutting.unfit
                self.laid_unfit.add(q.ident)
            self.on_belt.append(q)
            self.fed += 1
            self._feed_left = max(0, self._feed_left - 1)
        if len(laid) == 2:
            self.unfit.update({q.ident: "crossed" for q in laid})
            self.laid_unfit.update(q.ident for q in laid)
        self.lays += 1
        self._laid_at = when
        lay_pos = self.belt_pos - behind
        self._first_lay_pos = lay_pos if self._first_lay_pos is None else self._first_lay_pos
        self._last_lay_pos = lay_pos
        self._rear = min(extent_x(q)[0] for q in laid) - self.belt_pos

    def lay_travel(self) -> float | None:
        """m of belt per lay, first lay to last (None before the second)."""
        if self._first_lay_pos is None or self.lays < 2:
            return None
        return (self._last_lay_pos - self._first_lay_pos) / (self.lays - 1)

    def _across(self, a: Placed, ident: int) -> Placed:
        """A cutting laid over a's lower stem at a steep angle, its own lower stem crossing a's."""
        c = cuttings.sample(self.rng, variety=self.wc.variety)
        heading = a.heading + float(self.rng.choice([-1.0, 1.0]) * self.rng.uniform(math.radians(40), math.radians(90)))
        at_a = float(self.rng.uniform(0.3, 0.7)) * a.cutting.petiole_u
        at_b = float(self.rng.uniform(0.3, 0.7)) * c.petiole_u
        cross = np.array([a.x + at_a * math.cos(a.heading), a.y + at_a * math.sin(a.heading)])
        x, y = cross - at_b * np.array([math.cos(heading), math.sin(heading)])
        return Placed(c, float(x), float(y), heading, a.lift + a.cutting.stem_minor * 0.6, ident)

    def _touching(self, new: Placed) -> None:
        """The truth of crossed stems: a cutting another's stem touches where the jaws hold it (the petiole ± REACH)
        or crosses between its petiole and cut end, whether laid so or by chance."""
        def jaws(p: Placed) -> tuple[np.ndarray, np.ndarray]:
            end, pet = p.stem_end(0.0)[:2], p.petiole(0.0)[:2]
            up = (pet - end) / max(float(np.linalg.norm(pet - end)), 1e-9)
            return pet - REACH * up, pet + REACH * up

        def lower(p: Placed) -> tuple[np.ndarray, np.ndarray]:
            return p.stem_end(0.0)[:2], p.petiole(0.0)[:2]

        def whole(p: Placed) -> tuple[np.ndarray, np.ndarray]:
            tip = p.to_world(np.array([p.cutting.length, 0.0, 0.0]), 0.0)[0, :2]
            return p.stem_end(0.0)[:2], tip

        for old in self.on_belt:
            near = 0.5 * (old.cutting.stem_major + new.cutting.stem_major) + TOUCH_MARGIN
            for a, b in ((new, old), (old, new)):
                if a.ident not in self.unfit and (_segments(*jaws(a), *whole(b)) <= near
                                                  or _segments(*lower(a), *whole(b)) <= CROSSING):
                    self.unfit[a.ident] = "crossed"

    def grasp(self, tool: np.ndarray) -> Held | None:
        """Close the jaws at tool pose T_base_tool: the cutting held, or None (missed)."""
        bh = self.cfg.belt.height
        best, nearest = None, None
        for p in self.on_belt:
            pet = p.petiole(bh)
            stem_dir = np.array([math.cos(p.heading), math.sin(p.heading)])  # cut end → tip
            d = tool[:2, 3] - pet[:2]
            along, across = float(d @ stem_dir), float(d @ np.array([-stem_dir[1], stem_dir[0]]))
            if abs(tool[2, 3] - pet[2]) > 0.004:  # the jaws must reach the stem's height
                continue
            # Tool −y lies along the stem towards the cut end; the jaws close across it (tool x).
            jaw = -tool[:2, 1]
            a = -stem_dir
            yaw_err = math.atan2(float(a[0] * jaw[1] - a[1] * jaw[0]), float(jaw @ a))
            ok = (abs(across) <= self.wc.jaw_margin and abs(along) <= self.wc.jaw_half_length
                  and abs(yaw_err) <= self.wc.jaw_yaw_tolerance)
            if nearest is None or math.hypot(along, across) < nearest[0]:
                nearest = (math.hypot(along, across), p.ident, along, across, yaw_err)
            if ok and (best is None or math.hypot(along, across) < math.hypot(best[1], best[2])):
                best = (p, along, across)
        if best is None:
            if nearest is not None:
                log.info("jaws closed on nothing: nearest cutting %d %.1f mm along, %.1f mm across, %.0f° turned",
                         nearest[1], 1e3 * nearest[2], 1e3 * nearest[3], math.degrees(nearest[4]))
            return None
        p, along, across = best
        if self.wc.nudge_probability > 0 and self.rng.random() < self.wc.nudge_probability:
            h, d = p.heading, float(self.rng.uniform(*self.wc.nudge)) * (1 if across < 0 else -1)
            self.on_belt[self.on_belt.index(p)] = replace(p, x=p.x - d * math.sin(h), y=p.y + d * math.cos(h))
            log.info("a finger pushed cutting %d %.1f mm aside: the jaws closed on nothing", p.ident, 1e3 * abs(d))
            return None
        force = self.rng.uniform(*self.wc.grip_force)
        limit = self.rng.normal(*self.wc.shear_limit)
        roots = p.cutting.petiole_u + along < 0.012  # jaws on the lowest 12 mm: roots and cut end
        self.on_belt.remove(p)
        return Held(p, along, across, damaged=bool(force > limit or roots))

    def insert(self, held: Held, tool: np.ndarray) -> dict:
        """Stick the held cutting with the tool at T_base_tool: depth (m) and inclination (rad) it gets."""
        ins = self.cfg.insertion
        c = held.placed.cutting
        down = -tool[:3, 1]  # along the stem towards the cut end
        # The jaws hold `along` above the petiole; the cut end lies petiole_u + along further down, and the push
        # cylinder drives jaws and cutting its stroke further along the tool's stem axis.
        end = tool[:3, 3] + down * (c.end_distance + held.along + ins.push_stroke)
        surface = self.cfg.tray.origin[2]
        # Where the cell's pose puts the cut end (a medium that does not give way), then the medium's give.
        depth_cell = float(surface - end[2])
        depth = depth_cell + float(self.rng.normal(0, self.wc.medium_sigma))
        incl = float(math.asin(np.clip(-down[2], -1, 1)) + self.rng.normal(0, self.wc.incline_sigma))
        incl = min(incl, math.pi / 2)
        return {"depth_m": depth, "depth_cell_m": depth_cell, "inclination_rad": incl,
                "depth_ok": ins.depth_range[0] <= depth <= ins.depth_range[1],
                "vertical_ok": ins.inclination_range[0] <= incl <= ins.inclination_range[1],
                "damaged": held.damaged, "stem_end_xyz": end.tolist()}

    def dropped(self) -> bool:
        return bool(self.rng.random() < self.wc.drop_probability)

    def truth(self) -> list[Placed]:
        return list(self.on_belt)


def extent_x(p: Placed) -> tuple[float, float]:
    """The least and greatest base x of a cutting's parts, leaves and roots included."""
    xs = [p.to_world(np.column_stack([part.poly, np.zeros(len(part.poly))]), 0.0)[:, 0] for part in p.cutting.parts]
    return float(min(x.min() for x in xs)), float(max(x.max() for x in xs))


def _segments(a0: np.ndarray, a1: np.ndarray, b0: np.ndarray, b1: np.ndarray) -> float:
    """Least distance between the 2-D segments a0–a1 and b0–b1 (the cell's own, app.cell.grading, is not the
    twin's truth to borrow)."""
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
