"""The C kernel of the 3-5-3 planning (app/planning/_plan353c.c) against its numpy reference.

Joint peaks, joint scale and TCP peak to 1e-9 relative (in fact to ~1e-14, the TCP peak bit for bit) on
random moves and time triples, extreme ones included; the swarm's fitness and whole iterations as the
numpy loop gives them; the planners' results unchanged. With CI=true the kernel must be built; elsewhere
these tests skip where it is not.
"""

import dataclasses
import os
import subprocess

import numpy as np
import pytest

from app import build, transforms
from app.kinematics.fk import tool_velocity_batch
from app.planning import moves, poly353, pso
from app.planning.poly353 import Limits

RTOL = 1e-9


@pytest.fixture
def kernel():
    """app.planning._plan353c; a failure under CI=true where it is not built, elsewhere a skip."""
    if poly353.KERNEL == "c":
        return poly353._plan353c
    if os.environ.get("CI") == "true":
        pytest.fail("CI=true: the C planning kernel app.planning._plan353c must be importable "
                    "(build it with python -m app.build)")
    pytest.skip("the C planning kernel is not built (python -m app.build); poly353 runs numpy")


@pytest.fixture
def reference(monkeypatch):
    """Within a test: run poly353 and pso without the kernel (their numpy reference)."""
    def use():
        monkeypatch.setattr(poly353, "_plan353c", None)
    return use


@pytest.fixture(scope="module")
def move(cfg, arm):
    return moves.standard_move(cfg, arm)


def assert_close(got, want, rtol=RTOL):
    got, want = np.asarray(got), np.asarray(want)
    assert got.shape == want.shape
    assert np.all(np.isfinite(got) == np.isfinite(want))
    err = np.abs(got - want)
    assert np.all(err <= rtol * np.abs(want)), float(np.nanmax(err / np.where(want != 0, np.abs(want), 1.0)))


# --- moves and time triples ----------------------------------------------------------------------------

def random_moves(arm, rng, n):
    """n random waypoint sets in the joint ranges, some with a joint that does not move, some with a joint
    at rest through the first cubic (h1 = 0) or through the quintic (h = 0)."""
    out = []
    for k in range(n):
        w = rng.uniform(arm.lower, arm.upper, (4, 6))
        if k % 4 == 1:
            w[:, rng.integers(6)] = rng.uniform(-1.0, 1.0)  # zero motion
        if k % 5 == 2:
            j = rng.integers(6)
            w[1, j] = w[0, j]
        if k % 6 == 3:
            j = rng.integers(6)
            w[2, j] = w[1, j]
        out.append(w)
    return out


def interior_extrema_move():
    """Joint 1 starts and ends each via point slowly but moves far in the quintic (a velocity bump inside
    it); joint 2 reverses inside the quintic (h = 0 between two same-signed via velocities); joint 3
    overshoots. Every quintic here has its velocity peak strictly inside."""
    return np.array([
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        [0.02, 0.3, 0.5, 0.1, -0.2, 0.0],
        [1.5, 0.3, -0.4, 0.3, 0.6, 0.0],
        [1.52, 0.6, -0.9, 0.2, 0.61, 0.0],
    ])


def random_times(rng, n):
    """Ordinary triples, and log-uniform ones over 1e-6 .. 1e3 s (tiny, huge, extreme ratios)."""
    ordinary = rng.uniform(0.05, 2.0, (n, 3))
    extreme = np.exp(rng.uniform(np.log(1e-6), np.log(1e3), (n, 3)))
    return np.vstack([ordinary, extreme, [[1e-6, 1e-6, 1e-6], [1e3, 1e3, 1e3], [1e-6, 1e3, 1e-6]]])


def random_limits(arm, rng):
    return Limits(arm.max_velocity * rng.uniform(0.3, 3.0, 6), arm.max_acceleration * rng.uniform(0.3, 3.0, 6),
                  arm.max_tcp_speed * rng.uniform(0.5, 2.0))


def rotated_tool(arm):
    return dataclasses.replace(arm, T_flange_tool=transforms.make((0.01, -0.02, 0.12), (0.3, -0.2, 1.1)))


def offset_arm(arm):
    d = arm.d.copy()
    d[2] = 0.05
    return dataclasses.replace(arm, d=d, offset=np.array([0.1, -0.2, 0.3, -0.4, 0.5, -0.6]))


# --- the joint peaks and scale -------------------------------------------------------------------------

def test_joint_peaks_match_the_reference(kernel, arm, rng):
    for w in [*random_moves(arm, rng, 40), interior_extrema_move()]:
        times = random_times(rng, 40)
        vmax, amax = poly353.joint_peaks(w, times)
        want_v, want_a = poly353._joint_peaks_py(w, times)
        assert_close(vmax, want_v)
        assert_close(amax, want_a)


def test_zero_motion_gives_zero_peaks(kernel, rng):
    w = np.tile(rng.uniform(-1, 1, 6), (4, 1))
    times = random_times(rng, 10)
    vmax, amax = poly353.joint_peaks(w, times)
    assert np.all(vmax == 0.0) and np.all(amax == 0.0)
    lim = Limits(np.ones(6), np.ones(6), 1.0)
    assert np.all(poly353.joint_scale(w, times, lim) == 0.0)


def test_interior_extrema_are_found_and_attained(kernel):
    """The quintics' velocity peaks lie inside (above both via speeds); the kernel's peaks bound a dense
    sampling of the trajectory and are attained by it."""
    w = interior_extrema_move()
    times = np.array([[0.7, 1.3, 0.9], [0.2, 2.0, 0.4], [1.5, 0.3, 1.1], [0.05, 3.0, 0.05]])
    vmax, amax = poly353.joint_peaks(w, times)
    h1, h3 = np.abs(w[1] - w[0]), np.abs(w[3] - w[2])
    ends = np.maximum(3 * h1 / times[:, :1], 3 * h3 / times[:, 2:])
    assert np.all(vmax[:, :4] > ends[:, :4] * (1 + 1e-6))
    for i, t in enumerate(times):
        _, _, qd, qdd = poly353.trajectory(w, t).grid(20000.0 / t.sum())
        dense_v, dense_a = np.abs(qd).max(axis=0), np.abs(qdd).max(axis=0)
        assert np.all(dense_v <= vmax[i] * (1 + 1e-12) + 1e-12)
        assert np.allclose(dense_v, vmax[i], rtol=1e-5, atol=1e-12)
        assert np.all(dense_a <= amax[i] * (1 + 1e-12) + 1e-12)
        assert np.allclose(dense_a, amax[i], rtol=1e-3, atol=1e-12)


def test_joint_scale_matches_the_reference(kernel, arm, rng):
    for w in [*random_moves(arm, rng, 30), interior_extrema_move()]:
        times, lim = random_times(rng, 40), random_limits(arm, rng)
        assert_close(poly353.joint_scale(w, times, lim), poly353._joint_scale_py(w, times, lim))


# --- the TCP peak --------------------------------------------------------------------------------------

@pytest.mark.parametrize("variant", [None, rotated_tool, offset_arm])
def test_tcp_peak_matches_the_reference(kernel, arm, rng, variant):
    model = arm if variant is None else variant(arm)
    for w in [*random_moves(model, rng, 12), interior_extrema_move()]:
        times = random_times(rng, 20)
        assert_close(poly353.tcp_peak(model, w, times), poly353._tcp_peak_py(model, w, times))


@pytest.mark.parametrize("samples", [1, 2, 5, 64, 65, 100])
def test_tcp_peak_at_any_sample_count(kernel, arm, move, rng, samples):
    times = random_times(rng, 10)
    assert_close(poly353.tcp_peak(arm, move, times, samples), poly353._tcp_peak_py(arm, move, times, samples))


@pytest.mark.parametrize("rate", [1000.0, 250.0, 7.3, 0.4])
def test_grid_tcp_peak_matches_the_numpy_grid(kernel, arm, rng, rate):
    """The check of stretch_for_tcp: the max TCP speed where JointTrajectory.grid(rate) samples it."""
    lim = Limits.of(arm)
    for model in (arm, rotated_tool(arm), offset_arm(arm)):
        for w in random_moves(model, rng, 3):
            for t in (rng.uniform(0.05, 2.0, 3), np.array([0.3, 0.3, 0.3]), np.array([1.0, 1e-3, 2.5])):
                traj = poly353.trajectory(w, t)
                _, q, qd, _ = traj.grid(rate)
                want = np.linalg.norm(tool_velocity_batch(model, q, qd), axis=1).max()
                assert_close(poly353._grid_tcp_peak(model, w, t, traj, lim, rate), want)


# --- the swarm -----------------------------------------------------------------------------------------

def test_fitness_matches_the_reference(kernel, arm, rng):
    for w in [*random_moves(arm, rng, 10), interior_extrema_move()]:
        x = np.vstack([rng.uniform(1e-6, 1.0, (200, 3)), random_times(rng, 20)])
        lim = random_limits(arm, rng)
        exact, n_all = pso._fitness_py(arm, w, x, lim, np.full(len(x), np.inf))
        got, n = pso._fitness_of(arm, w, lim)(x, np.full(len(x), np.inf))
        assert n == n_all == len(x)
        assert_close(got, exact)
        # Bounds around the values: below them the values are the reference's, and so is n; elsewhere a
        # lower bound that is not below the bound.
        bound = exact * rng.choice([0.5, 0.999, 1.001, 2.0], len(x))
        want, n_want = pso._fitness_py(arm, w, x, lim, bound)
        got, n = pso._fitness_of(arm, w, lim)(x, bound)
        assert n == n_want
        below = want < bound
        assert np.array_equal(got < bound, below)
        assert_close(got[below], want[below])
        assert np.all(got[~below] >= bound[~below]) and np.all(got[~below] <= exact[~below] * (1 + RTOL))


@pytest.mark.parametrize("schedule", pso.SCHEDULES)
def test_swarm_matches_the_numpy_loop(kernel, arm, move, reference, schedule):
    settings = pso.SwarmSettings(iterations=60, seed=5)
    got = pso.swarm(arm, move, schedule, settings)
    again = pso.swarm(arm, move, schedule, settings)
    assert np.array_equal(got.times, again.times) and np.array_equal(got.history, again.history)
    assert got.evaluations == again.evaluations
    reference()
    want = pso.swarm(arm, move, schedule, settings)
    assert got.duration == pytest.approx(want.duration, rel=RTOL)
    assert_close(got.history, want.history)
    assert np.allclose(got.times, want.times, rtol=1e-6)
    assert abs(got.evaluations - want.evaluations) <= 0.01 * want.evaluations


def test_swarm_on_other_moves_matches_the_numpy_loop(kernel, arm, reference, rng):
    ws = [random_moves(arm, rng, 1)[0] * 0.5, interior_extrema_move()]
    settings = pso.SwarmSettings(particles=20, iterations=40, seed=2)
    got = [pso.swarm(arm, w, "improved", settings) for w in ws]
    reference()
    for g, w in zip(got, ws, strict=True):
        want = pso.swarm(arm, w, "improved", settings)
        assert g.duration == pytest.approx(want.duration, rel=RTOL)
        assert_close(g.history, want.history)


def test_optimum_matches_the_reference(kernel, arm, move, reference):
    times, duration = pso.optimum(arm, move, grid=40)
    reference()
    want_times, want = pso.optimum(arm, move, grid=40)
    assert duration == pytest.approx(want, rel=RTOL)


def test_feasible_and_stretch_match_the_reference(kernel, arm, move, reference):
    lim = Limits.of(arm)
    t = np.array([0.7, 1.3, 0.9])
    got = poly353.make_feasible(arm, move, t, lim)[0], poly353.stretch_for_tcp(arm, move, 0.5 * t, lim)[0]
    reference()
    want = poly353.make_feasible(arm, move, t, lim)[0], poly353.stretch_for_tcp(arm, move, 0.5 * t, lim)[0]
    for g, w in zip(got, want, strict=True):
        assert_close(g, w)


# --- the interface -------------------------------------------------------------------------------------

def test_odd_inputs_go_to_the_reference(kernel, arm, move):
    """Shapes the kernel does not take are left to numpy, which behaves with them as it always did."""
    t = np.array([0.7, 1.3, 0.9])
    with pytest.raises((ValueError, IndexError)):
        poly353.joint_scale(move, t, Limits.of(arm))  # (3,), not (1, 3)
    with pytest.raises(ValueError):
        poly353.tcp_peak(arm, move, t.reshape(1, 3), samples=0)
    times = np.asfortranarray(np.array([[0.7, 1.3, 0.9], [0.2, 2.0, 0.4]]))  # not C order: copied
    assert_close(poly353.joint_scale(move, times, Limits.of(arm)),
                 poly353._joint_scale_py(move, times, Limits.of(arm)))
    assert_close(poly353.joint_scale(move.astype(np.float32), times.astype(np.float32), Limits.of(arm)),
                 poly353._joint_scale_py(move.astype(np.float32), times.astype(np.float32), Limits.of(arm)),
                 rtol=1e-6)


def test_the_kernel_checks_its_arguments(kernel, arm, move):
    m = poly353._move(move, Limits.of(arm))
    x, out = np.full((4, 3), 0.5), np.empty(4)
    kernel.joint_scale(m, x, out)
    with pytest.raises(TypeError, match="arguments"):
        kernel.joint_scale(m, x)
    with pytest.raises(ValueError, match="wrong length"):
        kernel.joint_scale(m[:-1], x, out)
    with pytest.raises(ValueError, match="wrong length"):
        kernel.joint_scale(m, x, np.empty(3))
    with pytest.raises(TypeError, match="float64"):
        kernel.joint_scale(m, x.astype(np.float32), out)
    with pytest.raises((TypeError, ValueError, BufferError)):
        kernel.joint_scale(m, x, np.empty(8)[::2])  # not contiguous
    chain = poly353._chain(arm, 12)
    with pytest.raises(ValueError, match="wrong length"):
        kernel.tcp_peak(m, chain[:-1], x, out)
    bad = chain.copy()
    bad[33] = 11.5
    with pytest.raises(ValueError, match="wrong length"):
        kernel.tcp_peak(m, bad, x, out)
    r = np.zeros((2, 4, 3))
    state = (x.copy(), np.zeros((4, 3)), x.copy(), np.full(4, np.inf), r, 0.9, 1.0, 1.0, 0.2, 1e-6, 1.0)
    with pytest.raises(ValueError, match="wrong value"):
        kernel.step(m, chain, *state, 4)
    with pytest.raises(TypeError):
        kernel.step(m, chain, *state, "0")
    read_only = x.copy()
    read_only.flags.writeable = False
    with pytest.raises((TypeError, ValueError, BufferError)):
        kernel.step(m, chain, read_only, *state[1:], 0)


def test_a_build_of_another_source_is_not_used(kernel, monkeypatch):
    assert build.load_kernel(build.PLAN353C) == (poly353._plan353c, None)
    monkeypatch.setattr(poly353._plan353c, "SOURCE_SHA256", "0" * 64)  # as if _plan353c.c had changed
    kernel, why = build.load_kernel(build.PLAN353C)
    assert kernel is None and "another version of _plan353c.c" in why


def test_without_the_kernel_the_reference_runs(arm, move, reference):
    reference()
    assert poly353.pack(arm, move, Limits.of(arm)) is None and pso._step_of(arm, move, Limits.of(arm)) is None
    t = np.array([[0.7, 1.3, 0.9]])
    assert_close(poly353.joint_scale(move, t, Limits.of(arm)), poly353._joint_scale_py(move, t, Limits.of(arm)))
    res = pso.swarm(arm, move, settings=pso.SwarmSettings(particles=10, iterations=5))
    assert np.isfinite(res.duration)


# --- the build script ----------------------------------------------------------------------------------

def test_the_build_compiles_every_kernel_each_with_its_digest(monkeypatch, tmp_path):
    """With a compiler that fails on the IK kernel, the planning kernel and the real-time core are still built
    (exit 1); each command carries its own source's digest; the core is a plain library (no Python headers)."""
    monkeypatch.setattr(build.Kernel, "target", lambda self: tmp_path / f"{self.name}.so")
    commands = []

    def fake_run(cmd):
        commands.append(cmd)
        out = cmd[cmd.index("-o") + 1]
        if "_ikc.c" in " ".join(cmd):
            return subprocess.CompletedProcess(cmd, 1)
        open(out, "wb").close()
        return subprocess.CompletedProcess(cmd, 0)

    monkeypatch.setattr(build, "find_compiler", lambda: ["cc"])
    monkeypatch.setattr(build.subprocess, "run", fake_run)
    assert build.main() == 1
    assert [os.path.basename(c[c.index("-o") - 1]) for c in commands] == ["_ikc.c", "_plan353c.c", "_rtcore.c"]
    assert any(a.startswith("-DIKC_SOURCE_SHA256=") for a in commands[0])
    assert any(a.startswith("-DPLAN353C_SOURCE_SHA256=") for a in commands[1])
    assert any(a.startswith("-DRTCORE_SOURCE_SHA256=") for a in commands[2])
    assert "-pthread" in commands[2] and not any(a.startswith("-I") for a in commands[2])
    assert not (tmp_path / "_ikc.so").exists() and (tmp_path / "_plan353c.so").exists()
    # no temporary left behind
    assert sorted(p.name for p in tmp_path.iterdir()) == ["_plan353c.so", "_rtcore.so"]
