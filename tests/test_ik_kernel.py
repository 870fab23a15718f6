"""The C kernel of ik.solve (app/kinematics/_ikc.c) against its reference, ik._solve_py.

Same solutions (length, branches, within_limits, q to 1e-12, in fact bit for bit), same exceptions with
the same messages. With CI=true the kernel must be built; elsewhere these tests skip where it is not.
"""

import dataclasses
import gc
import math
import os
import sys

import numpy as np
import pytest

from app import build, transforms
from app.kinematics import ik
from app.kinematics.fk import fk

TOL = 1e-12


@pytest.fixture
def kernel():
    """app.kinematics._ikc.solve; a failure under CI=true where it is not built, elsewhere a skip."""
    if ik.KERNEL == "c":
        return ik._ikc.solve
    if os.environ.get("CI") == "true":
        pytest.fail("CI=true: the C IK kernel app.kinematics._ikc must be importable "
                    "(build it with python -m app.build)")
    pytest.skip("the C IK kernel is not built (python -m app.build); ik.solve runs _solve_py")


def assert_same(got, want):
    assert len(got) == len(want)
    for g, w in zip(got, want, strict=True):
        assert type(g) is ik.IKSolution
        assert type(g.q) is tuple and len(g.q) == 6 and all(type(x) is float for x in g.q)
        assert type(g.within_limits) is bool and type(g.branch) is int
        assert (g.branch, g.within_limits) == (w.branch, w.within_limits)
        for a, b in zip(g.q, w.q, strict=True):
            assert (math.isnan(a) and math.isnan(b)) or abs(a - b) <= TOL, (g, w)


def compare(kernel, model, pose, frame="tool", ref=None):
    """Both give the same solutions, or both raise the same exception with the same message."""
    try:
        want = ik._solve_py(model, pose, frame, ref)
    except Exception as e:  # the exception is what is compared
        with pytest.raises(type(e)) as got:
            kernel(model, pose, frame, ref)
        assert type(got.value) is type(e) and str(got.value) == str(e)
        return e
    got = kernel(model, pose, frame, ref)
    assert_same(got, want)
    return got


def random_q(model, rng, n):
    return rng.uniform(model.lower, model.upper, (n, 6))


# --- variants of the arm that reach the kernel's other paths ------------------------------------------

def rotated_tool(arm):
    """A tool turned against the flange (the R_tool·R_tool_flange path), offset sideways."""
    return dataclasses.replace(arm, T_flange_tool=transforms.make((0.01, -0.02, 0.12), (0.3, -0.2, 1.1)))


def offset_arm(arm):
    """A shoulder offset d3, joint offsets, and J4 wider than a turn (two wide joints)."""
    d = arm.d.copy()
    d[2] = 0.05
    lower, upper = arm.lower.copy(), arm.upper.copy()
    lower[3], upper[3] = -2 * math.pi, 2 * math.pi
    return dataclasses.replace(arm, d=d, offset=np.array([0.1, -0.2, 0.3, -0.4, 0.5, -0.6]),
                               lower=lower, upper=upper)


# --- random poses --------------------------------------------------------------------------------------

@pytest.mark.parametrize("frame", ["tool", "flange"])
def test_random_poses(kernel, arm, rng, frame):
    qs = random_q(arm, rng, 2000)
    refs = qs + rng.normal(0.0, 0.3, qs.shape)
    for q, ref in zip(qs, refs, strict=True):
        pose = fk(arm, q, frame)
        compare(kernel, arm, pose, frame)
        compare(kernel, arm, pose, frame, ref)


def test_random_poses_bit_for_bit(kernel, arm, rng):
    # The kernel evaluates the reference's expressions in its order with the same libm: exact equality.
    for q in random_q(arm, rng, 2000):
        pose = fk(arm, q)
        assert kernel(arm, pose, "tool", None) == ik._solve_py(arm, pose)


@pytest.mark.parametrize("variant", [rotated_tool, offset_arm])
def test_other_models(kernel, arm, rng, variant):
    model = variant(arm)
    for q in random_q(model, rng, 500):
        for frame in ("tool", "flange"):
            compare(kernel, model, fk(model, q, frame), frame, ref=q)


def test_dispatch_and_models_in_turn(kernel, arm, rng):
    # ik.solve is the kernel; the kernel keeps the last model's constants: switching must not mix them.
    assert ik._kernel_solve is kernel
    other = offset_arm(arm)
    for q in random_q(arm, rng, 50):
        for model in (arm, other, arm):
            pose = fk(model, q)
            assert_same(ik.solve(model, pose), ik._solve_py(model, pose))


# --- singular poses ------------------------------------------------------------------------------------

def pose_with_wrist_centre(arm, wc, rpy, frame):
    """A pose whose wrist centre is wc: the flange sits d6 along its own z from it."""
    r = transforms.rpy_to_matrix(rpy)
    flange = np.eye(4)
    flange[:3, :3], flange[:3, 3] = r, np.asarray(wc) + arm.d[5] * r[:, 2]
    return flange if frame == "flange" else flange @ arm.T_flange_tool


@pytest.mark.parametrize("frame", ["tool", "flange"])
@pytest.mark.parametrize("ref", [None, [0.4, -0.3, 0.2, -1.1, 0.5, 2.0], np.array([-2.0, 0, 0, 2.5, 0, 0])])
def test_wrist_singularity(kernel, arm, rng, frame, ref):
    for q in random_q(arm, rng, 100):
        q[4] = 0.0
        sols = compare(kernel, arm, fk(arm, q, frame), frame, ref)
        assert sols


@pytest.mark.parametrize("frame", ["tool", "flange"])
@pytest.mark.parametrize("ref", [None, [0.7, -0.3, 0.2, -1.1, 0.5, 2.0], (-2.9, 0.0, 0.0, 3.0, 0.0, 0.0)])
def test_shoulder_singularity(kernel, arm, rng, frame, ref):
    # The wrist centre on the J1 axis (x = y = 0), 0.4 m above the shoulder.
    wc = (0.0, 0.0, arm.d[0] + 0.4)
    for rpy in [(0.0, 0.0, 0.0), (0.3, -0.2, 1.0), (math.pi, 0.0, 0.0)] + list(rng.uniform(-3, 3, (30, 3))):
        sols = compare(kernel, arm, pose_with_wrist_centre(arm, wc, rpy, frame), frame, ref)
        assert len({s.branch for s in sols}) == 8
        if ref is not None:  # J1 taken from ref (branch 0 keeps it, up to the turn into the range)
            b0 = [s for s in sols if s.branch == 0][0]
            assert abs(math.remainder(b0.q[0] - ref[0], 2 * math.pi)) < 1e-12


def test_both_singular_at_once(kernel, arm):
    # Wrist centre on the J1 axis and the flange z along it: J1 and J4 both come from ref.
    for frame in ("tool", "flange"):
        for rpy in [(0.0, 0.0, 0.0), (math.pi, 0.0, 0.0), (0.0, 0.0, 1.3)]:
            pose = pose_with_wrist_centre(arm, (0.0, 0.0, arm.d[0] + 0.3), rpy, frame)
            compare(kernel, arm, pose, frame)
            compare(kernel, arm, pose, frame, [1.0, 0.0, 0.0, -0.5, 0.0, 0.0])


def test_infinite_ref_at_the_shoulder_singularity(kernel, arm):
    # J1 = ref[0] = inf reaches math.cos: "math domain error" in both.
    pose = pose_with_wrist_centre(arm, (0.0, 0.0, arm.d[0] + 0.4), (0.0, 0.0, 0.0), "flange")
    e = compare(kernel, arm, pose, "flange", [math.inf, 0, 0, 0, 0, 0])
    assert isinstance(e, ValueError)
    compare(kernel, arm, pose, "flange", [math.nan, 0, 0, math.nan, 0, 0])


# --- errors --------------------------------------------------------------------------------------------

def test_unreachable(kernel, arm):
    far = transforms.make((1.5, 0.2, 0.4), (0.0, 0.0, 0.0))
    e = compare(kernel, arm, far)
    assert isinstance(e, ik.Unreachable) and "from the shoulder" in str(e)
    compare(kernel, arm, far, "flange", ref=[0.0] * 6)
    near = transforms.make((0.0, 0.0, arm.d[0] + arm.d[5]), (0.0, 0.0, 0.0))  # wrist centre at the shoulder
    e = compare(kernel, arm, near, "flange")
    assert isinstance(e, ik.Unreachable) and "from the shoulder" in str(e)


def test_unreachable_inside_the_shoulder_offset(kernel, arm):
    model = offset_arm(arm)  # d3 = 0.05: nothing reaches the J1 axis
    pose = pose_with_wrist_centre(model, (0.0, 0.0, model.d[0] + 0.3), (0.0, 0.0, 0.0), "flange")
    e = compare(kernel, model, pose, "flange")
    assert isinstance(e, ik.Unreachable) and "shoulder offset" in str(e)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_pose(kernel, arm, bad):
    for i, j in [(0, 0), (1, 2), (2, 3)]:
        pose = fk(arm, np.zeros(6))
        pose[i, j] = bad
        e = compare(kernel, arm, pose)
        assert type(e) is ValueError and "NaN or infinite" in str(e)
        compare(kernel, arm, pose.tolist())


def test_finite_pose_whose_sum_overflows(kernel, arm):
    pose = np.eye(4)
    pose[0, 3] = pose[1, 3] = 1e308  # the reference's finiteness check sums the entries
    assert isinstance(compare(kernel, arm, pose), ValueError)


@pytest.mark.parametrize("pose", [np.eye(3), np.eye(4)[:3], np.zeros((4, 5)), np.zeros(16), np.zeros((4, 4, 4)),
                                  [[1.0, 0.0, 0.0]] * 3, [[1.0, 0.0, 0.0, 0.0]] * 5, [], ((1.0,) * 4,) * 3])
def test_malformed_pose(kernel, arm, pose):
    assert isinstance(compare(kernel, arm, pose), (ValueError, TypeError))


def test_bad_frame_and_ref(kernel, arm):
    pose = fk(arm, np.full(6, 0.3))
    e = compare(kernel, arm, pose, "base")
    assert type(e) is ValueError and "'base'" in str(e)
    assert isinstance(compare(kernel, arm, pose, None), ValueError)
    e = compare(kernel, arm, pose, "tool", [0.0] * 5)
    assert type(e) is ValueError and "got 5" in str(e)
    assert isinstance(compare(kernel, arm, pose, "tool", 3.0), TypeError)
    assert isinstance(compare(kernel, arm, pose, "tool", [0.0, 0, 0, "x", 0, 0]), ValueError)
    # Equal, not the same object: a frame built at run time, a ref given as strings and an array.
    compare(kernel, arm, pose, "".join(["fla", "nge"]), ["0.1", 0, 0, "0.2", 0, 0])
    compare(kernel, arm, pose, "tool", np.arange(6.0))


def test_python_code_run_by_the_arguments(kernel, arm):
    # A frame whose == solves for another model (the kernel's cached constants switch under it), and a
    # ref whose first element's __float__ empties the list.
    other = offset_arm(arm)
    pose = fk(arm, np.full(6, 0.4))

    class Frame:
        def __eq__(self, name):
            ik.solve(other, fk(other, np.zeros(6)))
            return name == "tool"

        __hash__ = None

    assert_same(kernel(arm, pose, Frame(), None), ik._solve_py(arm, pose, "tool"))

    class Emptying(float):
        def __float__(self):
            ref.clear()
            return 0.5

    ref = [Emptying(0.5), 0, 0, 0, 0, 0]
    with pytest.raises(IndexError):
        kernel(arm, pose, "tool", ref)
    ref = [Emptying(0.5), 0, 0, 0, 0, 0]
    with pytest.raises(IndexError):
        ik._solve_py(arm, pose, "tool", ref)


# --- other pose types -----------------------------------------------------------------------------------

class Sub(np.ndarray):
    """An ndarray subclass (it could override tolist): the kernel leaves it to _solve_py."""


def test_pose_types(kernel, arm, rng):
    for q in random_q(arm, rng, 50):
        pose = fk(arm, q)
        want = ik._solve_py(arm, pose)
        for p in [pose.tolist(), tuple(tuple(r) for r in pose.tolist()), pose.tolist()[:3] + [[0, 0, 0, 1]],
                  np.asfortranarray(pose), np.ascontiguousarray(pose[::-1])[::-1]]:  # read by the kernel
            assert_same(kernel(arm, p, "tool", None), want)
        for p in [list(pose), [list(r) for r in pose], pose.astype(np.float32), pose.view(Sub)]:
            assert_same(kernel(arm, p, "tool", None), ik._solve_py(arm, p))  # handed to _solve_py
        assert_same(kernel(arm, (r for r in pose.tolist()), "tool", None), want)
    ints = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.6], [0, 0, 0, 1]]  # ints are left to _solve_py (-0 is 0)
    assert_same(kernel(arm, ints, "tool", None), ik._solve_py(arm, ints))


def test_no_reference_leaks(kernel, arm):
    pose, ref = fk(arm, np.full(6, 0.2)), [0.1, 0.0, 0.0, 0.2, 0.0, 0.0]
    nan_pose = pose.copy()
    nan_pose[0, 0] = math.nan
    far = transforms.make((1.5, 0.0, 0.4), (0.0, 0.0, 0.0))
    watched = [pose, ref, nan_pose, far, arm, ik.IKSolution, ik.Unreachable]

    def calls(n):
        for _ in range(n):
            kernel(arm, pose, "tool", ref)
            kernel(arm, pose.tolist(), "flange", None)
            for bad in [(nan_pose, "tool", None), (far, "tool", None), (pose, "base", None), (pose, "tool", [0.0])]:
                with pytest.raises((ValueError, ik.Unreachable)):  # bad input, or a pose out of reach
                    kernel(arm, *bad)

    calls(1)  # the kernel keeps a reference to the last model
    gc.collect()
    before = [sys.getrefcount(o) for o in watched]
    calls(2000)
    gc.collect()
    assert [sys.getrefcount(o) for o in watched] == before


def test_a_build_of_another_source_is_not_used(kernel, monkeypatch):
    assert build.load_kernel(build.IKC) == (ik._ikc, None)
    monkeypatch.setattr(ik._ikc, "SOURCE_SHA256", "0" * 64)  # as if _ikc.c had changed since the build
    kernel, why = build.load_kernel(build.IKC)
    assert kernel is None and "another version of _ikc.c" in why


# --- the build script ---------------------------------------------------------------------------------

def test_build_without_a_compiler(monkeypatch, capsys):
    monkeypatch.setattr(build, "find_compiler", lambda: None)
    assert build.main() == 1
    err = capsys.readouterr().err.strip()
    assert "no C compiler found" in err and "\n" not in err
