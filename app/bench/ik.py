"""python -m app bench ik: our closed-form IK against the Rust OPW solver and pinocchio's iterative IK.

Keys: single_solve_us (median of per-pose times through ik.solve, all branches), batch_poses_per_s
(solve_batch), max_roundtrip_error_m / max_roundtrip_error_rad (FK of every valid solution of every pose
against the pose), opw_us (py-opw-kinematics, one pose a call), pinocchio_clik_us (damped least squares
from a seed 0.05 rad off, to 1e-10), speedup_vs_pinocchio.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time

import numpy as np

from app import config, transforms
from app.kinematics import ik
from app.kinematics.fk import fk_batch
from app.kinematics.model import ArmModel


def random_reachable(model: ArmModel, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """n poses made by FK from joint vectors drawn uniformly in the ranges: (q (n, 6), poses (n, 4, 4))."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(model.lower, model.upper, (n, 6))
    return q, fk_batch(model, q)


def _median_us(fn, items) -> float:
    times = []
    clock = time.perf_counter
    for it in items:
        t0 = clock()
        fn(it)
        times.append(clock() - t0)
    return statistics.median(times) * 1e6


def roundtrip_errors(model: ArmModel, poses: np.ndarray) -> tuple[float, float]:
    q, valid, _ = ik.solve_batch(model, poses)
    n = poses.shape[0]
    back = fk_batch(model, q.reshape(-1, 6)).reshape(n, 8, 4, 4)
    dp = np.linalg.norm(back[:, :, :3, 3] - poses[:, None, :3, 3], axis=-1)
    rel = np.einsum("nji,nbjk->nbik", poses[:, :3, :3], back[:, :, :3, :3])
    cos = np.clip((np.trace(rel, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    # arccos loses precision near 0: use the skew part's norm instead.
    skew = np.stack([rel[..., 2, 1] - rel[..., 1, 2], rel[..., 0, 2] - rel[..., 2, 0],
                     rel[..., 1, 0] - rel[..., 0, 1]], axis=-1)
    ang = np.arctan2(np.linalg.norm(skew, axis=-1) / 2.0, cos)
    return float(dp[valid].max()), float(ang[valid].max())


def opw_robot(model: ArmModel):
    """py-opw-kinematics set up as our arm; its flange frame is ours turned by π about z."""
    import py_opw_kinematics as opw

    km = opw.KinematicModel(a1=0.0, a2=-float(model.a[3]), b=float(model.d[2]), c1=float(model.d[0]),
                            c2=float(model.a[2]), c3=float(model.d[3]), c4=float(model.d[5]),
                            offsets=(0.0, -math.pi / 2, -math.pi / 2, 0.0, 0.0, 0.0),
                            flip_axes=(False,) * 6)
    return opw.Robot(km, degrees=False)


def pinocchio_clik(pm, data, frame_id: int, target, q0: np.ndarray, tol: float = 1e-10, iters: int = 200):
    """Damped least squares on the SE(3) log error, as in pinocchio's own IK example."""
    import pinocchio as pin

    q = q0.copy()
    damp = 1e-12
    for _ in range(iters):
        pin.framesForwardKinematics(pm, data, q)
        err = pin.log6(data.oMf[frame_id].actInv(target)).vector
        if np.linalg.norm(err) < tol:
            return q, True
        jac = pin.computeFrameJacobian(pm, data, q, frame_id, pin.LOCAL)
        jac = -pin.Jlog6(data.oMf[frame_id].actInv(target)) @ jac
        dq = -jac.T @ np.linalg.solve(jac @ jac.T + damp * np.eye(6), err)
        q = pin.integrate(pm, q, dq)
    return q, False


def main(argv: list[str], config_path: str | None = None) -> int:
    p = argparse.ArgumentParser(prog="app bench ik")
    p.add_argument("--poses", type=int, default=20000, help="random reachable poses (≥ 10,000)")
    p.add_argument("--seed", type=int, default=7)
    args = p.parse_args(argv)
    model = ArmModel.from_config(config.load(config_path))
    q_true, poses = random_reachable(model, max(args.poses, 10000), args.seed)
    pose_list = list(poses)

    for pose in pose_list[:200]:  # warm caches
        ik.solve(model, pose)
    single = _median_us(lambda t: ik.solve(model, t), pose_list[:10000])

    ik.solve_batch(model, poses[:1000])
    rates = []
    for _ in range(5):
        t0 = time.perf_counter()
        ik.solve_batch(model, poses)
        rates.append(poses.shape[0] / (time.perf_counter() - t0))
    err_m, err_rad = roundtrip_errors(model, poses)

    out = {"single_solve_us": round(single, 3), "batch_poses_per_s": round(statistics.median(rates)),
           "max_roundtrip_error_m": err_m, "max_roundtrip_error_rad": err_rad, "poses": poses.shape[0]}
    out["ik_kernel"] = ik.KERNEL

    try:
        from scipy.spatial.transform import RigidTransform

        robot = opw_robot(model)
        flange = poses @ np.linalg.inv(model.T_flange_tool) @ transforms.make((0, 0, 0), (0, 0, math.pi))
        rts = [RigidTransform.from_matrix(t) for t in flange[:3000]]
        for rt in rts[:100]:
            robot.inverse(rt)
        out["opw_us"] = round(_median_us(robot.inverse, rts), 3)
    except ImportError as e:  # benchmark-only dependency: requirements-bench.txt
        out["opw_us"] = None
        print(f"app bench ik: py-opw-kinematics not installed ({e})", file=sys.stderr)

    import pinocchio as pin

    from app.kinematics.urdf import pinocchio_model

    pm, fid = pinocchio_model(model)
    data = pm.createData()
    rng = np.random.default_rng(args.seed + 1)
    n_clik = 300
    targets = [pin.SE3(t[:3, :3], t[:3, 3]) for t in poses[:n_clik]]
    seeds = q_true[:n_clik] + rng.normal(0.0, 0.05, (n_clik, 6))
    converged = 0
    times = []
    for target, seed in zip(targets, seeds, strict=True):
        t0 = time.perf_counter()
        _, ok = pinocchio_clik(pm, data, fid, target, seed)
        times.append(time.perf_counter() - t0)
        converged += ok
    clik = statistics.median(times) * 1e6
    out.update({"pinocchio_clik_us": round(clik, 1), "pinocchio_clik_converged": converged / n_clik,
                "speedup_vs_pinocchio": round(clik / single, 1)})
    print(json.dumps(out))
    return 0
