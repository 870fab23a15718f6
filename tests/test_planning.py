"""Trajectories as the control loop will play them: through the points, at rest at the ends, in limits."""

import json

import numpy as np
import pytest

from app import layout
from app.cell.cycle import Cycle
from app.cell.values import CycleConfig
from app.cli import main
from app.errors import OutOfLimits
from app.kinematics import ik
from app.kinematics.fk import fk
from app.planning import moves, planner, poly353, pso, topp
from app.planning.planner import rest_to_rest_time
from app.planning.poly353 import Limits

TOL = 1e-9


@pytest.fixture(scope="module")
def move(cfg, arm):
    return moves.standard_move(cfg, arm)


@pytest.fixture(scope="module")
def plans(arm, move):
    return {m: planner.plan(arm, move, m) for m in planner.METHODS}


def test_353_is_continuous_through_the_via_points_and_rests_at_the_ends(move):
    times = np.array([0.7, 1.3, 0.9])
    traj = poly353.trajectory(move, times)
    eps = 1e-7
    for k, tv in enumerate(traj.starts[1:3]):
        before, after = traj.sample(tv - eps), traj.sample(tv + eps)
        for a, b, tol in zip(before, after, (1e-6, 1e-5, 1e-4), strict=True):
            assert np.abs(a - b).max() < tol
        assert np.abs(traj.sample(tv)[0] - move[k + 1]).max() < 1e-12
    for t, q in ((0.0, move[0]), (traj.duration, move[3])):
        pos, vel, acc = traj.sample(t)
        assert np.abs(pos - q).max() < 1e-12 and np.abs(vel).max() < 1e-12 and np.abs(acc).max() < 1e-9


def test_analytic_peaks_bound_dense_samples_and_are_attained(move):
    times = np.array([[0.7, 1.3, 0.9], [0.2, 2.0, 0.4], [1.5, 0.3, 1.1]])
    vmax, amax = poly353.joint_peaks(move, times)
    for i, t in enumerate(times):
        _, _, qd, qdd = poly353.trajectory(move, t).grid(20000.0)
        dense_v, dense_a = np.abs(qd).max(axis=0), np.abs(qdd).max(axis=0)
        assert np.all(dense_v <= vmax[i] + 1e-9) and np.allclose(dense_v, vmax[i], rtol=1e-5)
        assert np.all(dense_a <= amax[i] + 1e-9) and np.allclose(dense_a, amax[i], rtol=1e-3)


def test_time_scaling_law(arm, move):
    t = np.array([[0.7, 1.3, 0.9]])
    lim = Limits.of(arm)
    lam = poly353.feasible_scale(arm, move, t, lim)[0]
    assert poly353.feasible_scale(arm, move, 2 * t, lim)[0] == pytest.approx(lam / 2, rel=1e-12)


@pytest.mark.parametrize("method", planner.METHODS)
def test_every_method_stays_in_limits_at_1khz_and_passes_its_points(arm, move, plans, method):
    chk = planner.check(arm, plans[method].trajectory, move, rate=1000.0)
    assert chk.max_vel_ratio <= 1 + TOL and chk.max_acc_ratio <= 1 + TOL and chk.max_tcp_ratio <= 1 + TOL
    assert chk.via_error_rad < 1e-9 and chk.end_speed == 0.0


def test_swarms_reach_the_reference_optimum(plans):
    opt = plans["optimum"].duration
    for m in ("pso", "pso-printed", "pso-basic"):
        assert opt - 1e-6 <= plans[m].duration <= 1.01 * opt
    assert plans["ruckig"].duration < opt < plans["conventional"].duration


def test_path_timing_beats_the_joint_space_planners_where_the_tcp_limit_binds(arm, move, plans):
    # Slowing everything for the TCP's peak gives time away; timing along the path does not.
    t = plans["topp"].duration
    assert t < 0.9 * plans["ruckig"].duration
    assert t >= rest_to_rest_time(move[0], move[3], arm.max_velocity, arm.max_acceleration)
    assert planner.check(arm, plans["topp"].trajectory, move).max_tcp_ratio > 0.99  # the limit is what binds


def test_path_timing_on_a_straight_joint_move_is_the_trapezoid(arm):
    # One joint along a straight line, TCP limit out of the way: the optimum is known in closed form.
    a = arm.home.copy()
    b = a + np.array([1.2, 0, 0, 0, 0, 0])
    w = np.array([a, a + (b - a) / 3, a + 2 * (b - a) / 3, b])
    lim = Limits(arm.max_velocity, arm.max_acceleration, 100.0)
    traj = topp.plan(arm, w, lim)
    best = rest_to_rest_time(a, b, arm.max_velocity, arm.max_acceleration)
    assert best <= traj.duration <= best / np.sqrt(topp.MARGIN) * 1.01
    _, q, qd, _ = traj.grid(1000.0)
    assert np.abs(q[:, 1:] - a[1:]).max() < 1e-9  # the other joints stay
    assert np.abs(qd[:, 0]).max() == pytest.approx(arm.max_velocity[0], rel=1e-3)


def test_path_timing_holds_the_limits_where_the_path_doubles_back(arm, move):
    # There |q'| is small and the acceleration changes fast along the path: held at both ends of each grid
    # interval, it stays within the limit even sampled far finer than the control loop.
    w = np.array([move[0], move[3], move[0] + 0.2 * (move[3] - move[0]), move[3]])
    traj = topp.plan(arm, w)
    _, _, qd, qdd = traj.grid(20000.0)
    assert np.max(np.abs(qdd) / arm.max_acceleration) <= 1 + TOL
    assert np.max(np.abs(qd) / arm.max_velocity) <= 1 + TOL


def test_swarm_is_seeded_and_deterministic(arm, move):
    a = pso.swarm(arm, move, settings=pso.SwarmSettings(iterations=30, seed=3))
    b = pso.swarm(arm, move, settings=pso.SwarmSettings(iterations=30, seed=3))
    assert np.array_equal(a.times, b.times) and np.array_equal(a.history, b.history)
    assert np.all(np.diff(a.history) <= 0)


def test_learning_factor_schedules():
    s = pso.SwarmSettings()
    w1, c1a, c2a = pso.factors("improved", 1, 200, s)
    w2, c1b, c2b = pso.factors("improved", 200, 200, s)
    assert c1a > c1b and c2a < c2b and w1 > w2 == pytest.approx(0.4)
    assert pso.factors("printed", 200, 200, s)[1] > pso.factors("printed", 2, 200, s)[1]
    assert pso.factors("basic", 7, 200, s) == (0.55, 0.55, 0.55)


@pytest.mark.parametrize(
    ("mutate", "error", "message"),
    [
        (lambda w: w[:3], ValueError, "expected 4 points"),  # bad input
        (lambda w: np.where(np.arange(6) == 2, np.nan, w), ValueError, "finite"),
        (lambda w: w + np.array([0, 3.0, 0, 0, 0, 0]), OutOfLimits, "outside"),  # a motion the arm may not make
    ],
)
def test_bad_waypoints_are_refused(arm, move, mutate, error, message):
    with pytest.raises(error, match=message):
        planner.plan(arm, mutate(move.copy()), "conventional")


def test_non_positive_limits_are_refused(arm, move):
    bad = Limits(arm.max_velocity * np.array([1, 1, 0, 1, 1, 1]), arm.max_acceleration, arm.max_tcp_speed)
    with pytest.raises(ValueError, match="velocity limits"):
        planner.plan(arm, move, "pso", limits=bad)


def test_plan_command_writes_csv_json_and_plot(move, tmp_path, capsys):
    q = [",".join(f"{x:.9f}" for x in row) for row in move]
    csv, png = tmp_path / "t.csv", tmp_path / "t.png"
    args = ["plan", "--from", q[0], "--via", q[1], "--via", q[2], "--to", q[3], "--method", "conventional",
            "--out", str(csv), "--rate", "250", "--plot", str(png), "--json"]
    assert main(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert {"duration_s", "segment_times_s", "compute_ms", "max_vel_ratio", "max_acc_ratio",
            "max_tcp_speed"} <= set(out)
    data = np.loadtxt(csv, delimiter=",", skiprows=1)
    assert data.shape[1] == 19 and data[1, 0] == pytest.approx(1 / 250)
    assert data[-1, 0] == pytest.approx(out["duration_s"])
    assert png.stat().st_size > 10_000


def test_plan_command_bad_input(move, capsys):
    q = ",".join("0" for _ in range(6))
    assert main(["plan", "--from", q, "--via", q, "--to", q]) == 2
    assert "2 --via" in capsys.readouterr().err
    assert main(["plan", "--from", "0,0,0", "--via", q, "--via", q, "--to", q]) == 2
    assert main(["plan", "--from", q, "--via", q, "--via", q, "--to", "9,0,0,0,0,0"]) == 2
    assert "outside" in capsys.readouterr().err


def test_the_transfer_turns_the_cutting_about_the_vertical_where_that_is_faster(cfg, arm):
    """Upright, how the cutting is turned about its stem does not matter to the tray, but it does to the wrist:
    the cycle plans the transfer for the turn that gets there first, clear of the cell."""
    cyc = Cycle(cfg, arm, None, None, None)
    cc, cells, stem = CycleConfig(), layout.tray_cells(cfg), cfg.insertion.grip_to_stem_end
    pick = layout.pick_zone_points(cfg, 1, 1)[0]
    turned = plain = 0.0
    for yaw in (0.0, np.pi / 2):
        grasp = layout.grasp_pose(yaw, pick)
        q = ik.ik(arm, grasp)
        lift = grasp.copy()
        lift[2, 3] += cc.lift
        for cell in (3, 6, 12, 27):  # the last leans: over the far row the forearm would touch at 90°
            traj, _, alpha, turn = cyc.transfer(q, cell, stem)
            cyc.geometry.check(traj)
            end = fk(arm, traj.sample(traj.duration)[0])
            assert end == pytest.approx(layout.insertion_pose(cfg, cells[cell], alpha, turn=turn), abs=1e-6)
            # The same motion unturned: grasp, lift, above the cell, inserted.
            w = [q]
            for pose in (lift, layout.insertion_pose(cfg, cells[cell], alpha, cc.approach),
                         layout.insertion_pose(cfg, cells[cell], alpha)):
                w.append(ik.ik(arm, pose, current=w[-1]))
            unturned = planner.plan(arm, np.array(w), "topp").trajectory
            cyc.geometry.check(unturned)
            assert traj.duration <= unturned.duration + 1e-3
            turned, plain = turned + traj.duration, plain + unturned.duration
    assert turned < 0.9 * plain


def _off_axis(arm, traj, end: int, axis: np.ndarray, within: float) -> float:
    """m: the TCP's largest distance from the line through the leg's end (0 start, -1 goal) along `axis`, while
    it lies within `within` of that end along the axis."""
    _, q, _, _ = traj.grid(1000.0)
    p = np.array([fk(arm, qi)[:3, 3] for qi in (q if end == 0 else q[::-1])])
    d = p - p[0]
    along = d @ axis
    inside = np.argmax(along > within) if np.any(along > within) else len(p)
    return float(np.linalg.norm(d[:inside] - np.outer(along[:inside], axis), axis=1).max())


def _legs(cfg, arm, bend: bool = True) -> tuple[float, list[float], list[float]]:
    """Transfers from four pick-zone points into four tray cells and the approaches back, planned as the cycle
    plans them (with `bend`, their paths bent as gets there soonest): the TCP's largest distance from the via
    points' axes near the ends, and per leg the highest rise above its ends and the duration."""
    from app.cell.targets import Targets

    cyc = Cycle(cfg, arm, None, None, None)
    cc, targets = cyc.cc, Targets(cfg, cyc.cc, cyc.motion, None)
    up = np.array([0.0, 0.0, 1.0])
    length = cfg.insertion.grip_to_stem_end
    worst, peaks, durations = 0.0, [], []
    for i, pick in enumerate(layout.pick_zone_points(cfg, 2, 2)):
        grasp = layout.grasp_pose(0.6 * i, pick)
        q = ik.ik(arm, grasp)
        for cell in (0, 9, 22, 31):
            alpha = cyc.transfers.alpha[cell]
            ranked = ((cell, alpha, length), cyc.transfers.rank(q, cell, length, alpha, bend=bend))
            traj, _, alpha, turn = cyc.transfers.plan(q, cell, length, ranked)
            ins = fk(arm, traj.sample(traj.duration)[0])
            back, _, _ = targets.approach(traj.sample(traj.duration)[0], grasp, search=bend)
            worst = max(worst, _off_axis(arm, traj, 0, up, 0.7 * cc.lift),
                        _off_axis(arm, traj, -1, ins[:3, 1], 0.7 * cc.approach),
                        _off_axis(arm, back, 0, ins[:3, 1], 0.7 * cc.retract),
                        _off_axis(arm, back, -1, up, 0.7 * cc.lift))
            for leg in (traj, back):
                _, qs, _, _ = leg.grid(250.0)
                z = [fk(arm, qi)[2, 3] for qi in qs]
                peaks.append(max(z) - max(z[0], z[-1]))
                durations.append(leg.duration)
    return worst, peaks, durations


def test_the_jaws_leave_and_arrive_along_their_axis(cfg, arm, monkeypatch):
    """The paths' corners are rounded off, not their ends: the jaws come down onto the cutting and into the tray
    cell, and leave the stem they released, along the via point's axis, bent between the via points or not;
    between them the path rises far less than a chordal spline's, and the legs are shorter for it."""
    worst, _, _ = _legs(cfg, arm)
    assert worst <= 0.002
    worst, peaks, durations = _legs(cfg, arm, bend=False)
    assert worst <= 0.002
    monkeypatch.setattr(topp, "KNOT_EXPONENT", 1.0)
    _, chordal_peaks, chordal_durations = _legs(cfg, arm, bend=False)
    assert np.mean(peaks) < 0.8 * np.mean(chordal_peaks)
    assert np.mean(durations) < 0.95 * np.mean(chordal_durations)


def test_a_leg_bent_between_its_via_points_gets_there_sooner(cfg, arm):
    """The spline through the four points is one path of many between the via points: bent where its timing says,
    every leg of a tray's transfers and approaches is as fast or faster, and on average they are markedly
    faster, within every limit (topp.plan checks them at 1 kHz) and clear of the cell (the cycle's planning
    checks that)."""
    _, _, bent = _legs(cfg, arm)
    _, _, plain = _legs(cfg, arm, bend=False)
    assert all(b <= p + 2e-3 for b, p in zip(bent, plain, strict=True))
    assert np.mean(bent) < 0.98 * np.mean(plain)
