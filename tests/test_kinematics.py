"""The arm's kinematics as the cell relies on it: every IK answer puts the tool where it was asked."""

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from app import layout, transforms
from app.kinematics import ik, traversal
from app.kinematics.fk import fk, fk_batch, jacobian, link_frames
from app.kinematics.urdf import pinocchio_fk, pinocchio_model


def pose_error(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    return float(np.linalg.norm(a[:3, 3] - b[:3, 3])), transforms.rotation_angle(a[:3, :3].T @ b[:3, :3])


def test_every_solution_reproduces_the_pose_and_contains_the_source(arm, rng):
    for q in rng.uniform(arm.lower, arm.upper, (300, 6)):
        pose = fk(arm, q)
        sols = ik.solve(arm, pose)
        assert sols
        for s in sols:
            dp, dr = pose_error(fk(arm, s.q), pose)
            assert dp < 1e-9 and dr < 1e-9
            assert s.within_limits == arm.within_limits(s.q)
        assert min(np.abs(np.array(s.q) - q).max() for s in sols) < 1e-8


def test_flange_frame(arm, rng):
    q = rng.uniform(arm.lower, arm.upper)
    pose = fk(arm, q, frame="flange")
    assert any(np.abs(np.array(s.q) - q).max() < 1e-8 for s in ik.solve(arm, pose, frame="flange"))


def test_fk_equals_pinocchio_on_the_generated_urdf(arm, rng):
    pm, tool = pinocchio_model(arm)
    assert pm.nq == 6
    for q in rng.uniform(arm.lower, arm.upper, (500, 6)):
        ours, theirs = fk(arm, q), pinocchio_fk(pm, tool, q)
        assert np.abs(ours[:3, 3] - theirs[:3, 3]).max() < 1e-9
        assert np.abs(ours[:3, :3] - theirs[:3, :3]).max() < 1e-9


def test_batch_fk_and_ik_agree_with_the_scalar_path(arm, rng):
    q = rng.uniform(arm.lower, arm.upper, (200, 6))
    poses = fk_batch(arm, q)
    assert np.abs(poses[17] - fk(arm, q[17])).max() < 1e-12
    qb, valid, reachable = ik.solve_batch(arm, poses)
    assert reachable.all()
    for i in range(len(q)):
        scalar = {}
        for s in ik.solve(arm, poses[i]):
            scalar.setdefault(s.branch, []).append(s)
        for b in range(8):
            assert valid[i, b] == any(s.within_limits for s in scalar[b])
            if valid[i, b]:  # same angles, up to the turn of J6 (range ±360°)
                d = np.array(scalar[b][0].q) - qb[i, b]
                d[5] = (d[5] + math.pi) % (2 * math.pi) - math.pi
                assert np.abs(d).max() < 1e-9


def test_jacobian_matches_finite_differences(arm, rng):
    q = rng.uniform(arm.lower, arm.upper) * 0.5
    jac = jacobian(arm, q)
    h = 1e-6
    for i in range(6):
        dq = np.zeros(6)
        dq[i] = h
        a, b = fk(arm, q + dq), fk(arm, q - dq)
        assert np.allclose((a[:3, 3] - b[:3, 3]) / (2 * h), jac[:3, i], atol=1e-6)
        skew = (a[:3, :3] - b[:3, :3]) / (2 * h) @ fk(arm, q)[:3, :3].T
        assert np.allclose([skew[2, 1], skew[0, 2], skew[1, 0]], jac[3:, i], atol=1e-6)


def test_wrist_singularity_keeps_j4_where_it_is(arm):
    q = np.array([0.3, -0.4, 0.8, 0.7, 0.0, -0.2])
    pose = fk(arm, q)
    current = np.array([0.3, -0.4, 0.8, 0.25, 0.1, 0.0])
    sols = ik.solve(arm, pose, ref=current)
    for s in sols:
        dp, dr = pose_error(fk(arm, s.q), pose)
        assert dp < 1e-9 and dr < 1e-9
    chosen = ik.select(arm, sols, current)
    assert chosen.q[3] == pytest.approx(0.25)  # J4 stays; J6 takes the rest of θ4 + θ6
    assert chosen.q[4] == pytest.approx(0.0, abs=1e-12)
    assert chosen.q[3] + chosen.q[5] == pytest.approx(q[3] + q[5])
    assert ik.solve(arm, pose, ref=current) == sols  # deterministic


def test_shoulder_singularity_keeps_j1_where_it_is(arm):
    def wrist_x(q3: float) -> float:  # wrist centre (frame 4 origin) distance from the J1 axis, signed
        return link_frames(arm, [0.0, -0.6, q3, 0.0, 0.5, 0.0])[3][0, 3]

    q3 = brentq(wrist_x, 0.0, 2.5)
    q = np.array([0.0, -0.6, q3, 0.2, 0.5, 0.3])
    pose = fk(arm, q)
    current = np.array([0.4, -0.6, q3, 0.0, 0.0, 0.0])
    sols = ik.solve(arm, pose, ref=current)
    assert {round(s.q[0], 9) for s in sols} == {0.4, round(0.4 - math.pi, 9)}
    for s in sols:
        dp, dr = pose_error(fk(arm, s.q), pose)
        assert dp < 1e-9 and dr < 1e-9


def test_j6_has_every_representative_within_its_360_degree_range(arm):
    q = np.array([0.1, -0.3, 0.6, 0.2, 0.7, 1.0])
    sols = [s for s in ik.solve(arm, fk(arm, q)) if s.branch == 0]
    assert sorted(round(s.q[5], 9) for s in sols) == sorted([round(1.0, 9), round(1.0 - 2 * math.pi, 9)])


def test_out_of_every_range_says_which_joint(arm):
    # Tool pointing up, just above the base plane beside the column: inside the reach, but every branch
    # would have to fold a joint past its stop.
    pose = transforms.make([0.1, 0.0, 0.05], [0.0, 0.0, 0.0])
    sols = ik.solve(arm, pose)
    assert sols and not any(s.within_limits for s in sols)
    with pytest.raises(ik.OutOfLimits, match=r"branch 0: J\d .* outside"):
        ik.select(arm, sols, arm.home)


def test_unreachable_pose_says_how_far(arm):
    with pytest.raises(ik.Unreachable, match="reaches"):
        ik.solve(arm, transforms.make([1.5, 0.0, 0.3], [math.pi, 0, 0]))


@pytest.mark.parametrize("bad", [np.full((4, 4), np.nan), np.eye(3), [[1, 0, 0], [0, 1, 0]]])
def test_bad_pose_input(arm, bad):
    with pytest.raises(ValueError):
        ik.solve(arm, bad)


def test_nearest_selection_follows_the_current_joints(arm, rng):
    q = rng.uniform(arm.lower, arm.upper) * 0.6
    sols = [s for s in ik.solve(arm, fk(arm, q)) if s.within_limits]
    for s in sols:
        assert ik.select(arm, sols, np.array(s.q) + 1e-3).q == s.q


def test_default_layout_is_reachable_everywhere(cfg, arm):
    for cell in layout.tray_cells(cfg):
        for incl in cfg.insertion.inclination_range:
            for lift in (0.0, 0.06):
                q = ik.ik(arm, layout.insertion_pose(cfg, cell, incl, lift))
                assert arm.within_limits(q)
    for p in layout.pick_zone_points(cfg):
        for yaw in np.radians([0, 45, 90, 135, 180, -135, -90, -45]):
            assert arm.within_limits(ik.ik(arm, layout.grasp_pose(yaw, p)))


def test_insertion_pose_puts_the_cut_end_at_depth_and_angle(cfg):
    cell = layout.tray_cells(cfg)[5]
    alpha = math.radians(70)
    pose = layout.insertion_pose(cfg, cell, alpha)
    stem = -pose[:3, 1]
    end = pose[:3, 3] + stem * (cfg.insertion.grip_to_stem_end + cfg.insertion.push_stroke)
    assert end[2] == pytest.approx(cell[2] - cfg.insertion.depth)
    assert math.degrees(math.asin(-stem[2])) == pytest.approx(70)


def test_a_turned_insertion_still_enters_at_the_cell_centre_at_depth_and_angle(cfg):
    cell = layout.tray_cells(cfg)[5]
    ins = cfg.insertion
    for alpha in (math.radians(90), math.radians(70)):
        plain = layout.insertion_pose(cfg, cell, alpha)
        for turn in np.radians([-90, -40, 30, 90]):
            pose = layout.insertion_pose(cfg, cell, alpha, turn=turn)
            stem = -pose[:3, 1]
            end = pose[:3, 3] + stem * (ins.grip_to_stem_end + ins.push_stroke)
            at_surface = end - stem * (ins.depth / math.sin(alpha))
            assert at_surface == pytest.approx(cell, abs=1e-9)
            assert math.degrees(math.asin(-stem[2])) == pytest.approx(math.degrees(alpha))
            # The jaws' approach direction swings by the turn about the vertical.
            a, b = plain[:2, 2], pose[:2, 2]
            assert math.atan2(a[0] * b[1] - a[1] * b[0], a @ b) == pytest.approx(turn)


def test_traversal_selection_never_fails_on_the_default_layout(cfg, arm):
    rep = traversal.traverse(arm, [p for _, p in traversal.default_targets(cfg)])
    assert rep.targets == 64
    assert rep.selection_mutation == 0.0
    assert min(rep.branch_mutation.values()) > 0.0  # no fixed branch serves both belt and tray
