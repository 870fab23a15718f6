"""The calibration CLI: intrinsics and eye-to-hand on views rendered in a known truth meet their targets,
the real photographs calibrate, bad input gets one clear line, the check's prediction is honest and the
cell's start-up check refuses bad files with the reason."""

import math
import shutil
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from app import calibration, layout, transforms
from app.kinematics.fk import fk
from app.sim import truth
from app.sim.board import BoardRenderer, Look
from calib import check, handeye, intrinsics, plane, tray
from calib.__main__ import main
from calib.board import BoardError, Detection, parse
from calib.intrinsics import CalibrationFailed, View
from calib.live import take_samples, take_views
from calib.poses import generate
from calib.simulate import SimArm, SimBoardCamera, hand_held_poses

PHOTOS = Path("/work/shared/data/chessboard-photos")
HALF = replace(truth.CAMERA, width=640, height=512,
               K=np.array([[truth.CAMERA.K[0, 0] / 2, 0, (truth.CAMERA.K[0, 2] + 0.5) / 2 - 0.5],
                           [0, truth.CAMERA.K[1, 1] / 2, (truth.CAMERA.K[1, 2] + 0.5) / 2 - 0.5], [0, 0, 1]]))


def _one_line_error(capsys, *needles):
    err = capsys.readouterr().err.strip().splitlines()
    assert err and "Traceback" not in "\n".join(err)
    assert all(n in err[-1] for n in needles), err[-1]


@pytest.mark.parametrize(("spec", "needle"), [
    ("chessboard:9x6", "expected chessboard"), ("chessboard:9by6:0.02", "COLSxROWS"),
    ("chessboard:9x6:-1", "positive"), ("charuco:5x7:0.04:0.05:DICT_5X5_100", "smaller"),
    ("charuco:5x7:0.04:0.03:NOPE", "dictionary"), ("grid:9x6:0.02", "expected chessboard")])
def test_bad_board_specs_say_what_was_expected(spec, needle):
    with pytest.raises(BoardError, match=needle):
        parse(spec)


def test_intrinsics_on_rendered_views_within_half_percent(tmp_path, capsys):
    board = parse("chessboard:9x6:0.02")
    rng = np.random.default_rng(3)
    rend = BoardRenderer(HALF, board, seed=3)
    for i, T in enumerate(hand_held_poses(HALF, board, 12, rng)):
        cv2.imwrite(str(tmp_path / f"v{i:02d}.png"), rend.render(T, rng, Look.random(rng)))
    out = tmp_path / "camera.yaml"
    assert main(["intrinsics", "--images", str(tmp_path), "--board", board.spec, "-o", str(out)]) == 0
    cam = calibration.load_camera(out)
    for got, want in [(cam.K[0, 0], HALF.K[0, 0]), (cam.K[1, 1], HALF.K[1, 1]), (cam.K[0, 2], HALF.K[0, 2]),
                      (cam.K[1, 2], HALF.K[1, 2])]:
        assert abs(got - want) < 0.005 * want
    rec = calibration.read_yaml(out)["calibration"]
    assert 0 < rec["rms_px"] < 0.3 and rec["views"] >= 10
    assert (tmp_path / "camera_coverage.png").exists()
    assert "RMS" in capsys.readouterr().out


def test_intrinsics_on_real_photographs(tmp_path):
    # The square size is not documented: 25 mm nominal (it scales only the extrinsics).
    photos = tmp_path / "photos"
    photos.mkdir()
    for p in sorted(PHOTOS.glob("left*.jpg"))[:12]:
        shutil.copy(p, photos / p.name)
    out = tmp_path / "camera.yaml"
    assert main(["intrinsics", "--images", str(photos), "--board", "chessboard:9x6:0.025", "-o", str(out)]) == 0
    cam = calibration.load_camera(out)
    fx, fy, cx, cy = cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2]
    assert (cam.width, cam.height) == (640, 512)
    assert 400 < fx < 700 and abs(fx - fy) < 0.02 * fx  # a normal lens, square pixels
    assert abs(cx - 320) < 0.1 * 640 and abs(cy - 256) < 0.1 * 512
    assert calibration.read_yaml(out)["calibration"]["rms_px"] < 0.5


def test_too_few_views_and_no_board_are_one_clear_line(tmp_path, capsys):
    board = parse("chessboard:9x6:0.02")
    rng = np.random.default_rng(0)
    rend = BoardRenderer(HALF, board)
    few = tmp_path / "few"
    few.mkdir()
    for i, T in enumerate(hand_held_poses(HALF, board, 2, rng)):
        cv2.imwrite(str(few / f"v{i}.png"), rend.render(T, rng))
    assert main(["intrinsics", "--images", str(few), "--board", board.spec, "-o", str(tmp_path / "c.yaml")]) == 2
    _one_line_error(capsys, "found in 2 view(s)", "take more views")
    blank = tmp_path / "blank"
    blank.mkdir()
    cv2.imwrite(str(blank / "a.png"), np.full((512, 640), 128, np.uint8))
    assert main(["intrinsics", "--images", str(blank), "--board", board.spec, "-o", str(tmp_path / "c.yaml")]) == 2
    _one_line_error(capsys, "found in 0 view(s)")
    assert not (tmp_path / "c.yaml").exists()


def _camera_file(path: Path, cam, std=None) -> None:
    std = np.zeros(9) if std is None else std
    calibration.save_camera(path, cam, extra={"calibration": {"rms_px": 0.1, "std": dict(zip(
        check.INTRINSIC_KEYS, map(float, std), strict=True))}})


def test_handeye_on_rendered_samples_within_1mm_and_a_tenth_of_a_degree(tmp_path, cfg, arm, capsys):
    board = parse(truth.HANDEYE_BOARD)
    qs = generate(arm, cfg, HALF, truth.NOMINAL_T_BASE_CAMERA, board, n=15, seed=1)
    sim_arm = SimArm(arm.home)
    take_samples(sim_arm, SimBoardCamera(sim_arm, lambda q: fk(arm, q), board, seed=1, camera=HALF), qs,
                 tmp_path / "s", board, settle=0.0)
    cam_file, out = tmp_path / "camera.yaml", tmp_path / "handeye.yaml"
    _camera_file(cam_file, HALF)
    assert main(["handeye", "--samples", str(tmp_path / "s"), "--camera", str(cam_file), "-o", str(out)]) == 0
    T = calibration.load_handeye(out).T_base_camera
    assert np.linalg.norm(T[:3, 3] - truth.T_BASE_CAMERA[:3, 3]) <= 0.001
    assert math.degrees(transforms.rotation_angle(T[:3, :3].T @ truth.T_BASE_CAMERA[:3, :3])) <= 0.1
    rec = calibration.read_yaml(out)["calibration"]
    assert set(rec["methods"]) >= {"shah", "li", "tsai", "park", "horaud", "andreff", "daniilidis"}
    assert check.verify(cam_file, out).ok
    assert "kept" in capsys.readouterr().out


def test_degenerate_motions_are_refused_with_what_to_do(tmp_path, cfg, arm, capsys):
    board = parse(truth.HANDEYE_BOARD)
    q0 = generate(arm, cfg, HALF, truth.NOMINAL_T_BASE_CAMERA, board, n=15)[0]
    qs = [q0 + np.array([0, 0, 0, 0, 0, a]) for a in np.radians([-15, -10, -5, 0, 5, 10, 15])]
    sim_arm = SimArm(q0)
    take_samples(sim_arm, SimBoardCamera(sim_arm, lambda q: fk(arm, q), board, camera=HALF), qs,
                 tmp_path / "s", board, settle=0.0)
    cam_file = tmp_path / "camera.yaml"
    _camera_file(cam_file, HALF)
    assert main(["handeye", "--samples", str(tmp_path / "s"), "--camera", str(cam_file),
                 "-o", str(tmp_path / "h.yaml")]) == 2
    _one_line_error(capsys, "degenerate", "other axes")
    assert not (tmp_path / "h.yaml").exists()


def _projected(cam, T_camera_board, obj, rng, sigma):
    px = cam.project(obj @ T_camera_board[:3, :3].T + T_camera_board[:3, 3]) + rng.normal(0, sigma, (len(obj), 2))
    return Detection(px, np.arange(len(obj)), obj)


def test_predicted_grasp_error_is_within_a_factor_2_of_the_true_error(cfg, arm):
    """Over independent calibrations from noisy corners: the RMS true error at the pick zone against the
    mean predicted one."""
    board = parse(truth.HANDEYE_BOARD)
    obj = board.all_object_points()
    points = layout.pick_zone_points(cfg, 3, 3)
    qs = generate(arm, cfg, truth.CAMERA, truth.NOMINAL_T_BASE_CAMERA, board, n=15)
    true_sq, predicted = [], []
    for trial in range(6):
        rng = np.random.default_rng(100 + trial)
        views = [View(str(i), _projected(truth.CAMERA, T, obj, rng, 0.3))
                 for i, T in enumerate(hand_held_poses(truth.CAMERA, board, 12, rng))]
        intr = intrinsics.calibrate(views, (truth.CAMERA.width, truth.CAMERA.height))
        cam = intr.camera
        samples = []
        for i, q in enumerate(qs):
            T_bt = fk(arm, q)
            T_cb = transforms.inverse(truth.T_BASE_CAMERA) @ T_bt @ truth.T_TOOL_BOARD
            det = _projected(truth.CAMERA, T_cb, obj, rng, 0.3)
            samples.append(handeye.Sample(str(i), q, T_bt, det, handeye.pose_of(board, det, cam)))
        res = handeye.solve(samples, cam)
        predicted.append(np.sqrt(np.mean(check.predicted_error(cam, intr.covariance, samples, res, points) ** 2)))
        e = check.true_error(cam, res.best.T_base_camera, truth.CAMERA, truth.T_BASE_CAMERA, points)
        true_sq.append(np.mean(e ** 2))
    ratio = math.sqrt(np.mean(true_sq)) / np.mean(predicted)
    assert 0.5 <= ratio <= 2.0, ratio


def test_verify_refuses_missing_malformed_and_uncalibrated_files(tmp_path):
    cam = tmp_path / "camera.yaml"
    _camera_file(cam, HALF)
    v = check.verify(cam, tmp_path / "none.yaml")
    assert not v and "none.yaml" in v.reasons[0] and "readable" in v.reasons[0]
    bad = tmp_path / "bad.yaml"
    bad.write_text("translation: [0, 0.3, 0.8]\nrotation: [1, 1, 0, 0]\n")
    v = check.verify(cam, bad)
    assert not v and "unit quaternion" in v.reasons[0]
    nominal = tmp_path / "nominal.yaml"
    nominal.write_text("translation: [0, 0.3, 0.8]\nrotation: [1, 0, 0, 0]\n")
    v = check.verify(cam, nominal)
    assert not v and "run python -m calib handeye" in v.line()
    # A hand–eye made with other intrinsics than the camera file's.
    he = tmp_path / "he.yaml"
    calibration.save_handeye(he, calibration.HandEye(truth.T_BASE_CAMERA, 0.0001, 0.0001),
                             extra={"calibration": {"predicted_grasp_error_m": 0.0002, "camera": "0" * 16}})
    v = check.verify(cam, he)
    assert not v and "other intrinsics" in v.line()


def test_check_command_exits_1_with_the_reason(tmp_path, capsys):
    cam = tmp_path / "camera.yaml"
    _camera_file(cam, HALF)
    assert main(["check", "--camera", str(cam), "--handeye", str(tmp_path / "missing.yaml")]) == 1
    assert "calibration refused" in capsys.readouterr().out


def test_shipped_files_were_made_by_the_cli_and_pass_the_check():
    assert check.verify().ok
    rec = calibration.read_yaml(calibration.DEFAULT_HANDEYE)["calibration"]
    assert rec["samples"] >= 15 and rec["camera"] == check.fingerprint(calibration.load_camera())


class _Frames:
    """A camera stream of precomputed frames, as a FrameSource."""

    def __init__(self, frames, camera):
        self.frames, self.camera = list(frames), camera

    def read(self, timeout=1.0):
        from app.perception.frame import Frame

        if not self.frames:
            return None
        g = self.frames.pop(0)
        return Frame(cv2.cvtColor(g, cv2.COLOR_GRAY2RGB), np.zeros(g.shape, np.uint16), 0.0, 0)

    def close(self):
        pass


def test_live_mode_takes_a_view_when_the_board_is_still_and_somewhere_new(tmp_path):
    board = parse("chessboard:9x6:0.02")
    rng = np.random.default_rng(5)
    rend = BoardRenderer(HALF, board)
    poses = hand_held_poses(HALF, board, 3, rng)
    moving = [rend.render(transforms.make([0.01 * k, 0, 0]) @ poses[0], rng) for k in range(3)]
    frames = moving + [rend.render(poses[0], rng)] * 6 + [rend.render(poses[1], rng)] * 6 \
        + [rend.render(poses[0], rng)] * 6 + [rend.render(poses[2], rng)] * 6
    paths = take_views(_Frames(frames, HALF), board, 3, tmp_path)
    assert len(paths) == 3 and all(p.exists() for p in paths)


def test_plane_and_tray_recover_the_layout(cfg, arm):
    board = parse("chessboard:9x6:0.025")
    obj = board.all_object_points()
    rng = np.random.default_rng(2)
    T_base_board = transforms.make([0.1, 0.26, cfg.belt.height + 0.003], (math.pi, 0.0, 0.3))
    T_cb = transforms.inverse(truth.T_BASE_CAMERA) @ T_base_board
    views = [View("a", _projected(truth.CAMERA, T_cb, obj, rng, 0.1))]
    p = plane.fit(views, board, truth.CAMERA, truth.T_BASE_CAMERA, 0.003, np.array([0.18, 0.32]))
    assert abs(p.point[2] - cfg.belt.height) < 2e-4 and p.tilt_deg < 0.1
    cells = [(0, 0), (0, 7), (3, 0), (3, 7)]
    centres = layout.tray_cells(cfg).reshape(cfg.tray.rows, cfg.tray.cols, 3)
    measured = np.array([centres[r, c] for r, c in cells]) + rng.normal(0, 0.0003, (4, 3))
    fr = tray.fit(cells, measured, cfg.tray.pitch)
    assert np.linalg.norm(fr.origin - cfg.tray.origin) < 0.001 and abs(fr.yaw - cfg.tray.yaw) < 0.01
    with pytest.raises(CalibrationFailed, match="at least 2"):
        tray.fit(cells[:1], measured[:1], cfg.tray.pitch)


def test_samples_file_errors_name_the_key(tmp_path):
    (tmp_path / "samples.yaml").write_text(yaml.safe_dump({"samples": [{"image": "a.png", "q": [0, 1]}]}))
    with pytest.raises(CalibrationFailed, match=r"samples\[0\]"):
        handeye.read_samples_file(tmp_path)
