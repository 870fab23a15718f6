"""A URDF of the arm generated from its MD-H model, for pinocchio (and any URDF tool).

Each MD-H row RotX(α)·TransX(a)·RotZ(θ)·TransZ(d) becomes a revolute joint whose origin is
RotX(α)·Trans(a, 0, d) (TransZ commutes with RotZ) and whose axis is z. Fixed joints add the flange and
the tool (gripper tip) frames.
"""

from __future__ import annotations

import math

import numpy as np

from app import transforms
from app.kinematics.model import ArmModel

BASE, FLANGE, TOOL = "base", "flange", "tool"


def _origin(xyz, rpy) -> str:
    f = " ".join(f"{v:.12g}" for v in xyz)
    r = " ".join(f"{v:.12g}" for v in rpy)
    return f'<origin xyz="{f}" rpy="{r}"/>'


def _link(name: str, mass: float = 1.0) -> str:
    # Pinocchio and most URDF tools expect an inertial per moving link; kinematics does not use it.
    return (f'  <link name="{name}">\n    <inertial><mass value="{mass}"/>'
            f'<inertia ixx="0.001" iyy="0.001" izz="0.001" ixy="0" ixz="0" iyz="0"/></inertial>\n  </link>')


def urdf(model: ArmModel) -> str:
    """The URDF text. Joint names joint1..joint6; frames base, link1..link6, flange, tool."""
    parts = [f'<?xml version="1.0"?>\n<robot name="{model.name}">', f'  <link name="{BASE}"/>']
    parent = BASE
    for i in range(6):
        alpha, a, d = model.alpha[i], model.a[i], model.d[i]
        xyz = (a, -math.sin(alpha) * d, math.cos(alpha) * d)
        child = f"link{i + 1}"
        parts.append(_link(child))
        # θ offset: the joint origin is turned by it about z, so q = 0 stays the model's zero.
        rpy = transforms.matrix_to_rpy(transforms.rot_x(alpha) @ transforms.rot_z(model.offset[i]))
        parts.append(
            f'  <joint name="joint{i + 1}" type="revolute">\n    <parent link="{parent}"/><child link="{child}"/>\n'
            f"    {_origin(xyz, rpy)}\n    <axis xyz=\"0 0 1\"/>\n"
            f'    <limit lower="{model.lower[i]:.12g}" upper="{model.upper[i]:.12g}" '
            f'velocity="{model.max_velocity[i]:.12g}" effort="100"/>\n  </joint>'
        )
        parent = child
    tool = model.T_flange_tool
    parts.append(f'  <link name="{FLANGE}"/>')
    parts.append(f'  <joint name="flange_joint" type="fixed"><parent link="{parent}"/><child link="{FLANGE}"/>'
                 f"{_origin((0, 0, 0), (0, 0, 0))}</joint>")
    parts.append(f'  <link name="{TOOL}"/>')
    parts.append(f'  <joint name="tool_joint" type="fixed"><parent link="{FLANGE}"/><child link="{TOOL}"/>'
                 f"{_origin(tool[:3, 3], transforms.matrix_to_rpy(tool[:3, :3]))}</joint>")
    parts.append("</robot>\n")
    return "\n".join(parts)


def pinocchio_model(model: ArmModel):
    """(pin.Model, tool frame id) built from the generated URDF."""
    import pinocchio as pin

    pm = pin.buildModelFromXML(urdf(model))
    return pm, pm.getFrameId(TOOL)


def pinocchio_fk(pm, frame_id: int, q: np.ndarray) -> np.ndarray:
    """T_base_frame from pinocchio, for cross-checks."""
    import pinocchio as pin

    data = pm.createData()
    pin.framesForwardKinematics(pm, data, np.asarray(q, dtype=float))
    return data.oMf[frame_id].homogeneous
