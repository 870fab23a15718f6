"""The cycle's value types, which the cycle, the target choice, the transfer, grading and the report share: its
configuration ([motion], [gripper]) and the record of one cutting."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from app.config import CellConfig, read_section, toml
from app.names import Named
from app.planning import planner
from app.planning.planner import CellPlanner


class Grasp(Named):
    """How the jaws meet a cutting on a running belt ([motion] grasp)."""

    TRACK = "track"  # the tool rides the belt: the approach ends at its speed, the jaws close as it follows
    STOP = "stop"  # the belt stands for each grasp and runs again once the jaws hold


@dataclass(frozen=True)
class GripperConfig:
    """The jaws as the cell assumes them ([gripper]): where along and across the stem, and how far turned, they
    still take a cutting at the petiole. The twin keeps its own truth of the jaws beside it (app.sim.world)."""

    # m each side of the stem: opening 12.5 mm less a 6.4 mm stem, halved, less play
    margin: float = field(default=0.003, metadata=toml(positive=True))
    # m along the stem either side of the jaws' centre (MHZ2-16 jaws, 16 mm)
    half_length: float = field(default=0.008, metadata=toml(positive=True))
    # rad of turn between the jaws and the stem they still close on
    yaw_tolerance: float = field(default=math.radians(20),
                                 metadata=toml("yaw_tolerance_deg", positive=True, deg=True, below=90))

    @classmethod
    def from_config(cls, cfg: CellConfig) -> GripperConfig:
        return read_section(cls, cfg, "gripper")


@dataclass(frozen=True)
class CycleConfig:
    # The via points, m: above the belt after the grasp and above the target before it (lift), above the insertion
    # pose along the stem (approach: the cut end clears the medium) and back along it after the release (retract).
    # The spline through them rises about twice as high between them (app.planning.topp); within 70 % of these
    # heights of either end it keeps within 2 mm of the straight line along the via point's axis.
    lift: float = field(default=0.025, metadata=toml(positive=True))
    approach: float = field(default=0.025, metadata=toml(positive=True))
    retract: float = field(default=0.025, metadata=toml(positive=True))
    close_s: float = field(default=0.10, metadata=toml(positive=True))  # pneumatic actuation times
    open_s: float = field(default=0.08, metadata=toml(positive=True))
    push_s: float = field(default=0.15, metadata=toml(positive=True))
    method: CellPlanner = field(default=CellPlanner.TOPP, metadata=toml("planner", choices=planner.CELL_PLANNERS))
    grasp: Grasp = field(default=Grasp.STOP, metadata=toml())
    # s of the approach's end over which the tool takes up the belt's speed, and of the lift-off over which it
    # gives it up (grasp = "track")
    ride_in_s: float = field(default=0.3, metadata=toml(positive=True))
    # s from the jaws' close to the cell reading their switch (the I/O node's input, a few control periods on)
    sense_s: float = field(default=0.02, metadata=toml(positive=True))
    max_sigma: float = 0.002  # m: a target whose predicted position is less certain is refused
    max_yaw_sigma: float = math.radians(3)  # the jaws tolerate a turn of 20°; the yaw must be far surer
    # m: the petiole → cut end length sets the depth one for one (25–30 mm allowed around 27.5): a target whose
    # length is less certain waits for more frames (the belt holds it), and rides off if they never make it so
    max_length_sigma: float = 0.0005
    yaw_replan: float = math.radians(5)  # a precomputed plan whose target's yaw has since moved this far is redone
    # m: ... and one whose cutting newer frames predict this far from where the jaws would meet it
    max_drift: float = field(default=0.0004, metadata=toml(positive=True))
    plan_compute_s: float = 0.05  # s a choice and its plan take on the target device, when made at the start
    # s a bend's search (topp.bend) may take on the target device: searched only where the belt's valve has nothing
    # due sooner, for the cycle's step that switches it waits on the search
    bend_s: float = 0.3
    intercept_iterations: int = 3
    # a cutting the jaws closed beside is gone for again this often, while it is a target
    retries: int = field(default=1, metadata=toml(minimum=0))
    # s the belt stands for a cutting in the pick zone that is no target yet (a miss being found again, a track
    # still uncertain) before it runs on and lets that cutting go
    hold_s: float = field(default=2.0, metadata=toml(positive=True))
    # Where the belt holds a target the arm cannot be at in time: this share of the pick zone's length from its
    # upstream end. Far downstream, the belt runs longer before each stop (a stopped belt lays no feed) and the
    # grasps lie nearer the tray; 3 cm short of the zone's end leaves room for a plan's drift (README "The belt").
    hold_at: float = field(default=0.85, metadata=toml(share=True, what="a share of the pick zone, 0 to 1"))

    @classmethod
    def from_config(cls, cfg: CellConfig) -> CycleConfig:
        """The [motion] table of the cell configuration (the planner, the via points' heights, the valves'
        actuation times, retries, the belt's hold); the defaults where it has none."""
        return read_section(cls, cfg, "motion")


@dataclass
class CuttingRecord:
    track: int
    cell: int | None
    t_start: float
    t_grasp: float = math.nan  # when the cell knew what the jaws hold (sense_s after they met the stem)
    t_meet: float = math.nan  # when the jaws met the stem
    t_insert: float = math.nan
    t_end: float = math.nan
    target_xyz: list[float] = field(default_factory=list)
    grasp_tool_xyz: list[float] = field(default_factory=list)
    insert_tool_xyz: list[float] = field(default_factory=list)
    stem_length: float = math.nan
    stem_length_sigma: float = math.nan  # its 1-σ as measured when chosen (m)
    outcome: str = ""
    plan_s: list[float] = field(default_factory=list)
    inclination: float = math.nan  # rad, as planned for the cell
    turn: float = math.nan  # rad, of the insertion about the vertical (layout.insertion_pose)
    rank_s: float = math.nan  # s computing the transfer's candidates, while the arm went for the cutting
    tracks_stamp: float = math.nan  # stamp of the newest frame in the tracks when the jaws closed
    retry: bool = False  # missed, and to be gone for again (its track disturbed, a target once more)
    fault: str = ""  # the fault that ended the cycle while this cutting was in hand
    # s: per leg (approach, transfer) the longer of the joints' rest-to-rest time and the TCP's straight line at
    # its speed limit, plus the valves' times; lower_bound_joint_s counts the joints alone
    lower_bound_s: float = math.nan
    lower_bound_joint_s: float = math.nan
