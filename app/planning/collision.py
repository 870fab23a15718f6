"""Every planned motion against the cell's fixed geometry and the arm itself, with pinocchio's collision
module (coal), before it is streamed.

What the cell is (CellGeometry, built once from the configuration): the arm's links as capsules on the
pinocchio model of the generated URDF, the gripper's body and fingers on the flange, and the fixed world —
floor, belt, tray, the camera on its mount. What one check needs (pinocchio's GeometryData) is made per
call, so a geometry can be shared between threads.

The fingers are meant to reach the belt (they close on a stem lying on it) and are not checked against it;
everything else is, with a margin: a trajectory is sampled at `rate` (100 Hz), and the arm's capsules are
5 mm larger than the bodies, what the tool covers between two samples at the 0.5 m/s TCP limit, so a
contact cannot slip between them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from app import layout
from app.config import CellConfig
from app.errors import Collision  # the planning family's, re-exported: collision.Collision
from app.kinematics import urdf
from app.kinematics.model import ArmModel
from app.planning.trajectory import JointTrajectory


@dataclass(frozen=True)
class Capsule:
    link: str  # URDF link (frame) it rides on; "base" = fixed
    a: tuple[float, float, float]
    b: tuple[float, float, float]
    radius: float


# The SJ603-A's links as capsules in their own frames (no public CAD: sized from the arm's photographs and
# its MD-H lengths, a little generous).
ARM = {
    "column": Capsule("base", (0, 0, 0.05), (0, 0, 0.30), 0.085),
    "upper_arm": Capsule("link2", (0, 0, 0), (0.272, 0, 0), 0.055),
    "forearm": Capsule("link3", (0, 0, 0), (0, 0.28, 0), 0.045),
    "wrist": Capsule("link5", (0, 0, 0), (0, 0.099, 0), 0.035),
    "gripper": Capsule("flange", (0, 0, 0.0), (0, 0, 0.065), 0.022),  # MHZ2-16 body
    "fingers": Capsule("flange", (0, 0, 0.065), (0, 0, 0.100), 0.008),
}
# Which arm bodies may touch which: neighbours along the chain share a joint and overlap by construction.
SELF_PAIRS = [("column", "forearm"), ("column", "wrist"), ("column", "gripper"), ("column", "fingers"),
              ("upper_arm", "gripper"), ("upper_arm", "fingers"), ("upper_arm", "wrist")]
NOT_AGAINST = {("fingers", "belt"), ("column", "floor")}


def _segment_placement(a: np.ndarray, b: np.ndarray):
    import pinocchio as pin

    d = b - a
    length = float(np.linalg.norm(d))
    z = d / length if length > 1e-12 else np.array([0.0, 0.0, 1.0])
    x = np.cross(z, [1.0, 0.0, 0.0])
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    R = np.column_stack([x, np.cross(z, x), z])
    return pin.SE3(R, (a + b) / 2), length


class CellGeometry:
    """What the cell is, for collision checks: arm bodies and the fixed world."""

    def __init__(self, cfg: CellConfig, model: ArmModel, T_base_camera: np.ndarray | None = None,
                 margin: float = 0.005) -> None:
        import coal
        import pinocchio as pin

        self.model = model
        self.pm = pin.buildModelFromXML(urdf.urdf(model))
        self.gm = pin.GeometryModel()
        for name, c in ARM.items():
            frame = self.pm.getFrameId(c.link) if c.link != "base" else 0
            joint = self.pm.frames[frame].parentJoint if c.link != "base" else 0
            at_frame = self.pm.frames[frame].placement if c.link != "base" else pin.SE3.Identity()
            place, length = _segment_placement(np.array(c.a, float), np.array(c.b, float))
            self._add(name, joint, frame, at_frame * place, coal.Capsule(c.radius + margin, length))
        for name, centre, size, yaw in self._world(cfg, T_base_camera):
            R = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1.0]])
            self._add(name, 0, 0, pin.SE3(R, np.asarray(centre, float)), coal.Box(*size))
        arm, world = list(ARM), [g.name for g in self.gm.geometryObjects if g.name not in ARM]
        pairs = [(a, w) for a in arm for w in world if (a, w) not in NOT_AGAINST] + SELF_PAIRS
        ids = {g.name: i for i, g in enumerate(self.gm.geometryObjects)}
        for a, b in pairs:
            self.gm.addCollisionPair(pin.CollisionPair(ids[a], ids[b]))

    def _add(self, name: str, joint: int, frame: int, placement, shape) -> None:
        import pinocchio as pin

        self.gm.addGeometryObject(pin.GeometryObject(name, joint, frame, placement, shape))

    @staticmethod
    def _world(cfg: CellConfig, T_base_camera: np.ndarray | None) -> list:
        b, t = cfg.belt, cfg.tray
        out = [("floor", (0.0, 0.0, -0.025), (3.0, 3.0, 0.05), 0.0),
               # The belt's top run and frame; the cuttings lie on its surface at belt height.
               ("belt", (0.075, 0.32, b.height - 0.03), (1.10, 0.16, 0.06), 0.0)]
        cells = layout.tray_cells(cfg)
        lo, hi = cells.min(axis=0), cells.max(axis=0)
        c, yaw = (lo + hi) / 2, t.yaw
        rx, ry = np.array([math.cos(yaw), math.sin(yaw)]), np.array([-math.sin(yaw), math.cos(yaw)])
        ext = np.abs(np.array([(hi - lo)[:2] @ rx, (hi - lo)[:2] @ ry])) + t.pitch
        out.append(("tray", (c[0], c[1], t.origin[2] - t.size[2] / 2), (ext[0], ext[1], t.size[2]), yaw))
        if T_base_camera is not None:
            p = T_base_camera[:3, 3]
            out.append(("camera", tuple(p + [0.0, 0.0, 0.02]), (0.20, 0.06, 0.06), 0.0))
            # The mount: a beam from the camera to the belt frame's far side, then a post down to it.
            out.append(("camera_beam", (p[0], p[1] + 0.10, p[2] + 0.07), (0.06, 0.26, 0.04), 0.0))
        return out

    def contact(self, q: np.ndarray) -> tuple[str, str] | None:
        """The first pair of bodies in contact at joints q (with the margin), or None."""
        import pinocchio as pin

        data, gdata = self.pm.createData(), pin.GeometryData(self.gm)
        return self._contact(data, gdata, q)

    def _contact(self, data, gdata, q: np.ndarray) -> tuple[str, str] | None:
        import pinocchio as pin

        if pin.computeCollisions(self.pm, data, self.gm, gdata, np.asarray(q, float), True):
            for k, res in enumerate(gdata.collisionResults):
                if res.isCollision():
                    p = self.gm.collisionPairs[k]
                    return self.gm.geometryObjects[p.first].name, self.gm.geometryObjects[p.second].name
        return None

    def check(self, traj: JointTrajectory, rate: float = 100.0) -> None:
        """Raise Collision at the first sample of `traj` where two bodies touch."""
        import pinocchio as pin

        n = max(2, int(math.ceil(traj.duration * rate)) + 1)
        ts = np.linspace(0.0, traj.duration, n)
        q = traj.sample_many(ts)[0]
        data, gdata = self.pm.createData(), pin.GeometryData(self.gm)
        for t, qi in zip(ts, q, strict=True):
            hit = self._contact(data, gdata, qi)
            if hit:
                raise Collision(*hit, float(t), qi)
