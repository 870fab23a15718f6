"""The simulated cell: the real cycle, detector, localiser, tracker, IK and planner against the twin's
belt, camera, arm and valves, on simulated time (deterministic for a seed).

Time advances in control periods. Frames are captured at the camera's rate and their detections reach the
tracker after the configured perception latency of the target device, stamped with the capture time. The
cell's calibration is an estimate: the twin renders through its true camera (app.sim.truth), the cell
computes with the files the calibration CLI made from views of that camera.
"""

from __future__ import annotations

import logging
import math
import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app import calibration, layout
from app.cell.cycle import RUNNING, CuttingRecord, Cycle, CycleConfig
from app.cell.traybook import TrayBook
from app.config import CellConfig
from app.kinematics.fk import fk
from app.kinematics.model import ArmModel
from app.perception.localize import Localizer, LocalizerConfig
from app.perception.tracker import Tracker, TrackerConfig
from app.planning.collision import CellGeometry
from app.planning.trajectory import JointTrajectory
from app.record.sink import NullSink, Sink, record_control
from app.sim import render, truth
from app.sim.camera import SimCamera
from app.sim.world import Held, World, WorldConfig

log = logging.getLogger("sim")


@dataclass(frozen=True)
class SimConfig:
    cuttings: int = 32
    seed: int = 0
    disordered: bool = False
    frame_rate: float = 5.0
    perception_latency: float = 0.06  # s: TensorRT fp16 YOLOv5s on the Orin Nano, capture to tracks
    time_limit: float = 600.0  # simulated seconds
    drop_probability: float = 0.002  # a cutting slipping from closed jaws on the way to the tray
    nudge_probability: float = 0.0  # a cutting pushed aside by the closing jaws (a miss; it lies on)


class CanArm:
    """The arm as the cycle sees it, through the real control stack: the CiA 402 master and the supervised
    control loop against simulated drives and I/O node on python-can's virtual bus, in lockstep with the
    twin's time (one control cycle per period). The valves' outputs, as the simulated I/O node receives
    them, act on the world: jaws close on a cutting or on nothing, the push sticks what the jaws hold."""

    def __init__(self, cfg: CellConfig, model: ArmModel, world: World) -> None:
        from app.control.settings import ControlSettings
        from app.control.valves import ValveOutputs
        from app.sim.drives import control_on_sim

        self.model, self.world = model, world
        self.rig = control_on_sim(ControlSettings.from_config(cfg), model.home, lockstep=True)
        self.rig.loop.enable()
        self.rig.wait_for(lambda st: st.mode.value == "holding", 5.0)
        self._outputs = ValveOutputs()
        self._seen = ValveOutputs()
        self._pending = False
        self.now = 0.0
        self.held: Held | None = None
        self.results: list[dict] = []
        self._drop_at: float | None = None
        self._grasp_err: list[float] = []

    def tick(self, now: float) -> None:
        """One control cycle of the real loop, then the world's answer to what the I/O node now outputs."""
        self.now = now
        self.rig.step()
        self._pending = False
        io = self.rig.sim.io
        out = self.rig.loop.status.valves
        tool = fk(self.model, self.rig.loop.status.q_actual)
        if out.gripper_closed and not self._seen.gripper_closed:
            self.world.advance(now)
            before = {p.ident: p.petiole(self.world.cfg.belt.height) for p in self.world.on_belt}
            self.held = self.world.grasp(tool)
            io.jaws_blocked = self.held is not None
            if self.held is not None:
                self._grasp_err = (tool[:3, 3] - before[self.held.placed.ident]).tolist()
                # A cutting slipping from the jaws does so on the way, half a second after the grasp.
                self._drop_at = now + 0.5 if self.world.dropped() else None
        if out.cylinder_extended and not self._seen.cylinder_extended and self.held is not None:
            self.results.append({"ident": self.held.placed.ident, "grasp_error": self._grasp_err,
                                 **self.world.insert(self.held, tool)})
        if not out.gripper_closed and self._seen.gripper_closed:
            self.held, io.jaws_blocked = None, False
        if self.held is not None and self._drop_at is not None and now >= self._drop_at:
            log.info("the cutting fell from the gripper")
            self.held, io.jaws_blocked, self._drop_at = None, False, None
        self._seen = out

    def play(self, traj: JointTrajectory) -> None:
        self.rig.loop.play(traj)
        self._pending = True

    def busy(self) -> bool:
        return self._pending or self.rig.loop.status.mode.value == "moving"

    def joints(self) -> np.ndarray:
        # Where the loop holds the arm: a new trajectory must start exactly there.
        return self.rig.loop.status.q_command.copy()

    def set_valve(self, name: str, on: bool) -> None:
        from dataclasses import replace

        field_name = {"gripper": "gripper_closed", "push": "cylinder_extended", "belt": "belt_running"}[name]
        self._outputs = replace(self._outputs, **{field_name: on})
        self.rig.loop.set_valves(self._outputs)

    def gripper_closed_empty(self) -> bool | None:
        return self.rig.loop.status.inputs.gripper_closed

    def fault(self) -> str | None:
        f = self.rig.loop.status.fault
        return None if f is None else str(f)

    def close(self) -> None:
        self.rig.close()


class SimCell:
    """The twin and the real cell on one simulated clock, advanced one control period per `step()`. The
    caller owns pacing: `run` steps as fast as it can; the service paces it to the wall clock."""

    def __init__(self, cfg: CellConfig, detector, sc: SimConfig, workdir: Path, sink: Sink | None = None,
                 fresh: bool = True) -> None:
        self.cfg, self.sc, self.detector = cfg, sc, detector
        self.sink = sink or NullSink()
        self.model = ArmModel.from_config(cfg)
        self.camera_info = calibration.load_camera()
        self.T_base_camera = calibration.load_handeye().T_base_camera
        wc = WorldConfig(belt_speed=cfg.belt.speed, disordered=sc.disordered,
                         drop_probability=sc.drop_probability, nudge_probability=sc.nudge_probability)
        self.world = World(cfg, wc, np.random.default_rng(sc.seed + 1))
        # The belt already carries cuttings up to just before the pick zone, as on a line that runs.
        self.world.prefill(cfg.belt.pick_x[0] - 0.02)
        self.world.feed(sc.cuttings * 3)
        self.t = 0.0
        # The twin's camera is the true one; the cell computes with what `python -m calib sim` measured of it.
        rend = render.Renderer(truth.CAMERA, truth.T_BASE_CAMERA, cfg.belt.height, seed=sc.seed)
        self.camera = SimCamera(self.world, rend, np.random.default_rng(sc.seed + 2), lambda: self.t)
        self.localizer = Localizer(self.camera_info, self.T_base_camera, LocalizerConfig(cfg.belt.height))
        self.tracker = Tracker(TrackerConfig(belt_speed_prior=cfg.belt.speed))
        self.arm = CanArm(cfg, self.model, self.world)
        workdir.mkdir(parents=True, exist_ok=True)
        book_path = workdir / "traybook.json"
        if fresh and book_path.exists():
            book_path.unlink()
        self.book = TrayBook.open(book_path, cfg.tray.rows * cfg.tray.cols)
        self.cycle = Cycle(cfg, self.model, self.arm, self.tracker, self.book, CycleConfig.from_config(cfg),
                           sink=self.sink, geometry=CellGeometry(cfg, self.model, self.T_base_camera))
        self.period = self.arm.rig.settings.period  # the twin's time steps are the control loop's cycles
        self._next_frame = 0.0
        self._pending: list = []
        self._valves: dict[str, bool] = {}

    def handled(self) -> int:
        """Cuttings gone for (a miss gone for again counts once)."""
        return len({r.track for r in self.cycle.records})

    def done(self) -> bool:
        # A last cutting whose grasp missed ends the run there: it counts as missed, not gone for again.
        return self.handled() >= self.sc.cuttings or self.t >= self.sc.time_limit

    def step(self) -> None:
        """One control period: a frame when one is due, perception results whose latency has passed, one
        cycle of the control loop, one step of the cycle."""
        t, sc = self.t, self.sc
        if t >= self._next_frame:
            frame = self.camera.read()
            self.sink.frame(frame)
            self._pending.append((t + sc.perception_latency, frame))
            self._next_frame += 1.0 / sc.frame_rate
        while self._pending and self._pending[0][0] <= t:
            _, frame = self._pending.pop(0)
            dets = self.detector.detect(frame.rgb)
            obs = self.localizer.observe(dets, frame.depth, frame.stamp)
            tracks = self.tracker.update(obs, frame.stamp)
            self.sink.detections(frame.stamp, frame.seq, dets)
            self.sink.observations(frame.stamp, obs)
            self.sink.tracks(frame.stamp, tracks)
        self.arm.tick(t)
        self._valves = record_control(self.sink, t, self.arm.rig.loop.status, self._valves)
        self.cycle.step(t)
        self.t = round(t + self.period, 9)

    def progress_line(self) -> str:
        c = self.cycle
        return (f"t {self.t:6.1f} s  handled {self.handled()}/{self.sc.cuttings}  phase {c.phase:<9} "
                f"tracks {len(self.tracker.tracks())} {c.waiting:<12}")

    def report(self) -> dict:
        self.world.advance(self.t)
        return report(self.cycle.records, self.arm.results, self.cfg, self.world.t, self.world.fell_off)

    def close(self) -> None:
        self.arm.close()


def run(cfg: CellConfig, detector, sc: SimConfig, workdir: Path, progress: bool = True,
        sink: Sink | None = None) -> dict:
    """Run the twin until sc.cuttings cuttings were handled (stuck or missed); the report's figures."""
    cell = SimCell(cfg, detector, sc, workdir, sink)
    cell.cycle.start(0.0)
    try:
        while not cell.done():
            cell.step()
            if progress and cell.cycle.state == RUNNING:
                sys.stderr.write("\r" + cell.progress_line())
        if progress:
            sys.stderr.write("\n")
    finally:
        cell.close()
    return cell.report()


def report(records: list[CuttingRecord], results: list[dict], cfg: CellConfig, t_end: float,
           passed: int = 0) -> dict:
    # Per cutting, its last attempt: one missed and then gone for again and stuck is stuck.
    last = {r.track: r for r in records}
    tries = Counter(r.track for r in records)
    done = sorted((r for r in last.values() if r.outcome == "planted"), key=lambda r: r.t_end)
    n = len(last)
    ends = [r.t_end for r in done]
    cycles = np.diff([records[0].t_start, *ends]) if done else np.array([])
    depth_ok = [stuck_r["depth_ok"] for stuck_r in results]
    vert_ok = [stuck_r["vertical_ok"] for stuck_r in results]
    damaged = [stuck_r["damaged"] for stuck_r in results]
    grasp_err = np.array([[abs(a) for a in r["grasp_error"]] for r in results]) if results else np.zeros((0, 3))
    lb = [r.lower_bound_s for r in done if math.isfinite(r.lower_bound_s)]
    # Insertion error: where the cut end went against the nearest cell centre at the configured depth.
    cells = layout.tray_cells(cfg)
    ins_err = []
    for r in results:
        e = np.array(r["stem_end_xyz"])
        c = cells[int(np.argmin(np.linalg.norm(cells[:, :2] - e[:2], axis=1)))]
        ins_err.append(np.abs(e - (c - np.array([0.0, 0.0, cfg.insertion.depth]))))
    ins_err = np.array(ins_err).reshape(-1, 3)
    grasp_s = [r.t_grasp - r.t_start for r in done]
    insert_s = [r.t_insert - r.t_grasp for r in done]
    cycle_s = float(np.mean(cycles)) if len(cycles) else math.nan
    out = {
        "cycle_s": cycle_s,
        "grasp_s": float(np.mean(grasp_s)) if grasp_s else math.nan,
        "insert_s": float(np.mean(insert_s)) if insert_s else math.nan,
        "other_s": cycle_s - (float(np.mean(grasp_s)) + float(np.mean(insert_s))) if grasp_s else math.nan,
        "grasp_err_mm": {k: 1000 * float(grasp_err[:, i].mean()) if len(grasp_err) else math.nan
                         for i, k in enumerate("xyz")},
        "insert_err_mm": {k: 1000 * float(ins_err[:, i].mean()) if len(ins_err) else math.nan
                          for i, k in enumerate("xyz")},
        "depth_ok_pct": 100.0 * float(np.mean(depth_ok)) if depth_ok else math.nan,
        "vertical_ok_pct": 100.0 * float(np.mean(vert_ok)) if vert_ok else math.nan,
        # Missed: every cutting the cell went for and did not stick (jaws closed on nothing, or it fell).
        "missed_pct": 100.0 * (n - len(done)) / n if n else math.nan,
        "damage_pct": 100.0 * float(np.mean(damaged)) if damaged else math.nan,
        "per_hour": 3600.0 / cycle_s if cycle_s and math.isfinite(cycle_s) else 0.0,
        "lower_bound_s": float(np.mean(lb)) if lb else math.nan,
        "planted": len(done),
        "handled": n,
        "retried": sum(k > 1 for k in tries.values()),  # cuttings gone for again after a miss
        # Cuttings that left the belt without reaching the tray: off its end, or taken away by hand from a
        # stopped belt; the ones never gone for and the ones whose grasp missed.
        "passed_unpicked": passed,
        "sim_time_s": t_end,
        "depths_mm": [1000 * r["depth_m"] for r in results],
    }
    return out
