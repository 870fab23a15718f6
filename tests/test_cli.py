"""The command line as people and scripts use it: JSON out, exit code 2 and one line for bad input."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from app import transforms
from app.cli import main
from app.kinematics.fk import fk

REPO = __import__("pathlib").Path(__file__).resolve().parents[1]


def test_ik_json_lists_every_solution_and_the_selection(arm, capsys):
    q = np.array([0.2, -0.5, 0.9, 0.1, 0.6, -0.3])
    pose = fk(arm, q)
    xyz, rpy = pose[:3, 3], transforms.matrix_to_rpy(pose[:3, :3])
    assert main(["ik", *map(str, [*xyz, *rpy]), "--current", *map(str, q + 0.01), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"solutions", "selected"}
    assert all(len(s["q"]) == 6 and isinstance(s["within_limits"], bool) for s in out["solutions"])
    assert np.allclose(out["selected"], q, atol=1e-9)


def test_ik_frame_flange(arm, capsys):
    pose = fk(arm, [0.2, -0.5, 0.9, 0.1, 0.6, -0.3], frame="flange")
    args = [*pose[:3, 3], *transforms.matrix_to_rpy(pose[:3, :3])]
    assert main(["ik", *map(str, args), "--frame", "flange", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["selected"] is not None


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["ik", "2", "0", "0.3", "0", "0", "0"], "unreachable"),
        (["ik", "nan", "0", "0.3", "0", "0", "0"], "finite"),
        (["ik", "0.3", "0", "0.3", "0", "0"], "arguments"),
        (["ik", "0.3", "0", "0.3", "0", "0", "x"], "not a number"),
        (["ik", "0.3", "0", "0.3", "0", "0", "0", "--current", "0", "0"], "expected"),
        (["--config", "/nonexistent.toml", "ik", "0.3", "0", "0.3", "0", "0", "0"], "readable"),
        (["bench", "nosuch"], "no benchmark"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(argv, message, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err


def test_out_of_limits_still_prints_the_branches_and_exits_2(capsys):
    assert main(["ik", "0.1", "0", "0.05", "0", "0", "0", "--json"]) == 2
    cap = capsys.readouterr()
    assert json.loads(cap.out)["selected"] is None and "outside" in cap.err


def test_python_m_app_runs_without_traceback():
    r = subprocess.run([sys.executable, "-m", "app", "ik", "2", "0", "0", "0", "0", str(math.pi)],
                       cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr and r.stderr.count("\n") == 1


def test_urdf_command_writes_a_loadable_urdf(tmp_path):
    import pinocchio as pin

    out = tmp_path / "arm.urdf"
    assert main(["kin", "urdf", "-o", str(out)]) == 0
    model = pin.buildModelFromUrdf(str(out))
    assert model.nq == 6 and model.existFrame("tool")


def test_traverse_reports_mutation_rates(capsys):
    assert main(["kin", "traverse", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["targets"] == 64 and out["selection_mutation"] == 0.0 and len(out["branch_mutation"]) == 8
