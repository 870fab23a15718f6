"""python -m calib …: camera intrinsics, eye-to-hand calibration, belt plane, tray frame, and the check.

Bad input or a calibration that cannot be made: one line on stderr saying what to do, exit code 2.
`check` exits 1 when the calibration is refused.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from app import calibration, config, layout
from app.calibration import CalibrationError
from app.files import OutputError, check_writable
from app.perception.source import CameraError
from app.usage import OneLineParser, UsageError
from calib import check, handeye, intrinsics
from calib.board import Board, BoardError, parse
from calib.intrinsics import CalibrationFailed


def _board(spec: str) -> Board:
    try:
        return parse(spec)
    except BoardError as e:
        raise UsageError(str(e)) from None


def _cfg(args: argparse.Namespace) -> config.CellConfig:
    try:
        return config.load(args.config)
    except config.ConfigError as e:
        raise UsageError(str(e)) from None


def _model(cfg: config.CellConfig):
    from app.kinematics.model import ArmModel

    return ArmModel.from_config(cfg)


# ---- intrinsics ----------------------------------------------------------------------------------------

def cmd_intrinsics(args: argparse.Namespace) -> int:
    board = _board(args.board)
    out = Path(args.out)
    if args.camera == "live":
        from calib.live import UvcCamera, take_views

        nominal = calibration.load_camera(args.nominal)
        src = UvcCamera(args.device, nominal)
        try:
            folder = Path(args.images or out.with_name(out.stem + "_views"))
            take_views(src, board, args.views, folder)
        finally:
            src.close()
    else:
        folder = Path(args.images)
    views, size, missing = intrinsics.load_views(folder, board)
    if missing:
        print(f"no board in {len(missing)} image(s): {', '.join(missing[:8])}{' …' if len(missing) > 8 else ''}",
              file=sys.stderr)
    res = intrinsics.calibrate(views, size, name=args.name, fix_k3=not args.free_k3)
    calibration.save_camera(out, res.camera, extra={"calibration": {"board": board.spec, **res.summary()}},
                            note=f"python -m calib intrinsics --board {board.spec}: {len(views)} views of {folder}")
    picture = Path(args.picture) if args.picture else out.with_name(out.stem + "_coverage.png")
    example = cv2.imread(str(folder / views[0].name), cv2.IMREAD_GRAYSCALE)
    intrinsics.picture(picture, views, res, example)
    K = res.camera.K
    print(f"fx {K[0, 0]:.2f} ± {res.std[0]:.2f}  fy {K[1, 1]:.2f} ± {res.std[1]:.2f}  cx {K[0, 2]:.2f} ± "
          f"{res.std[2]:.2f}  cy {K[1, 2]:.2f} ± {res.std[3]:.2f} px;  distortion "
          + " ".join(f"{v:.4f}" for v in res.camera.D))
    print(f"RMS {res.rms_px:.3f} px over {sum(not v.rejected for v in res.views)} views")
    for v in res.views:
        print(f"  {v.name:<24} {v.corners:4d} corners  {v.rms_px:.3f} px{'  rejected' if v.rejected else ''}")
    for p in res.coverage.problems:
        print(f"coverage: {p}", file=sys.stderr)
    print(f"wrote {out} and {picture}")
    return 0


# ---- hand–eye ------------------------------------------------------------------------------------------

def _solve_handeye(args: argparse.Namespace, folder: Path, cfg: config.CellConfig):
    from app.kinematics.fk import fk

    cam_path = Path(args.camera)
    cam = calibration.load_camera(cam_path)
    board = handeye.board_of(folder, args.board)
    model = _model(cfg)
    samples, missing = handeye.load_samples(folder, board, cam, lambda q: fk(model, q))
    if missing:
        print(f"no board in {len(missing)} sample(s): {', '.join(missing[:8])}", file=sys.stderr)
    if len(samples) < handeye.RECOMMENDED_SAMPLES:
        print(f"{len(samples)} samples: {handeye.RECOMMENDED_SAMPLES} or more are recommended for 1 mm",
              file=sys.stderr)
    res = handeye.solve(samples, cam)
    cov = check.camera_covariance(calibration.read_yaml(cam_path))
    points = layout.pick_zone_points(cfg, 3, 3)
    predicted = check.predicted_error(cam, cov, samples, res, points)
    return cam, board, samples, res, float(np.sqrt(np.mean(predicted ** 2)))


def cmd_handeye(args: argparse.Namespace) -> int:
    cfg = _cfg(args)
    if args.auto:
        _auto(args, cfg)
    elif not args.samples:
        raise UsageError("calib handeye: give --samples DIR (or --auto to take them)")
    folder = Path(args.samples)
    cam, board, samples, res, predicted = _solve_handeye(args, folder, cfg)
    best = res.best
    T = best.T_base_camera
    extra = {"calibration": {
        "method": best.method, "samples": len(samples), "board": board.spec,
        "camera": check.fingerprint(cam),
        "residual_rms_px": best.residuals.rms_px, "residual_max_m": float(best.residuals.position_m.max()),
        "predicted_grasp_error_m": predicted,
        "std_translation_m": [float(v) for v in np.sqrt(np.diag(res.covariance)[3:])],
        "std_rotation_rad": [float(v) for v in np.sqrt(np.diag(res.covariance)[:3])],
        "methods": {s.method: {"rms_m": s.residuals.rms_m, "rms_rad": s.residuals.rms_rad,
                               "rms_px": s.residuals.rms_px} for s in res.solutions},
    }}
    he = calibration.HandEye(T, best.residuals.rms_m, best.residuals.rms_rad)
    calibration.save_handeye(args.out, he, note=f"python -m calib handeye: {len(samples)} samples of {folder}, "
                             f"{best.method}", extra=extra)
    print(handeye.table(res))
    print(f"camera in base: translation {np.round(T[:3, 3], 5).tolist()} m, quaternion xyzw "
          f"{np.round(calibration.matrix_to_quat(T[:3, :3]), 6).tolist()}")
    print(f"predicted grasp error from calibration at the pick zone: {1e3 * predicted:.2f} mm (RMS)")
    print(f"wrote {args.out}")
    return 0


def _auto(args: argparse.Namespace, cfg: config.CellConfig) -> None:
    from app.kinematics.fk import fk
    from calib import live, poses

    if not args.samples:
        raise UsageError("calib handeye --auto: give --samples DIR to keep the samples in")
    folder = Path(args.samples)
    if folder.exists() and any(folder.iterdir()):
        raise UsageError(f"calib handeye --auto: {folder} exists and is not empty; choose a new folder")
    model = _model(cfg)
    board = _board(args.board or (_sim_board() if args.sim else ""))
    cam = calibration.load_camera(args.camera)
    # The poses are planned with the camera's pose as the files (or the design) have it: a rough one will do.
    T_guess = calibration.load_handeye(args.guess).T_base_camera
    qs = poses.generate(model, cfg, cam, T_guess, board, n=args.n, seed=args.seed)
    if args.sim:
        from calib.simulate import SimArm, SimBoardCamera

        arm = SimArm(model.home)
        live.take_samples(arm, SimBoardCamera(arm, lambda q: fk(model, q), board, seed=args.seed), qs, folder,
                          board, settle=0.0)
        return
    arm = live.ControlArm(cfg)
    src = live.UvcCamera(args.device, cam)
    try:
        live.take_samples(arm, src, qs, folder, board)
    finally:
        src.close()
        arm.close()


def _sim_board() -> str:
    from app.sim import truth

    return truth.HANDEYE_BOARD


# ---- plane, tray ---------------------------------------------------------------------------------------

def cmd_plane(args: argparse.Namespace) -> int:
    from calib import plane

    cfg = _cfg(args)
    board = _board(args.board)
    cam = calibration.load_camera(args.camera)
    T = calibration.load_handeye(args.handeye).T_base_camera
    views, size, _ = intrinsics.load_views(Path(args.images), board)
    if size != (cam.width, cam.height):
        raise UsageError(f"calib plane: images are {size[0]}x{size[1]} px, the camera file {cam.width}x{cam.height}")
    centre = np.array([np.mean(cfg.belt.pick_x), np.mean(cfg.belt.pick_y)])
    p = plane.fit(views, board, cam, T, args.thickness, centre)
    plane.save(Path(args.out), p, note=f"python -m calib plane: {len(views)} views of {args.images}")
    print(f"belt plane: height {p.point[2]:.4f} m at the pick zone centre, tilt {p.tilt_deg:.2f}°, "
          f"corners within {1e3 * p.rms_m:.2f} mm RMS")
    print(f"cell.toml: layout.belt.height = {p.point[2]:.4f}   (was {cfg.belt.height})")
    print(f"wrote {args.out}")
    return 0


def cmd_tray(args: argparse.Namespace) -> int:
    from app.kinematics.fk import fk
    from calib import check as chk
    from calib import tray

    cfg = _cfg(args)
    kind, pts = tray.read_points(Path(args.points))
    cells = [c for c, _ in pts]
    if kind == "touched":
        model = _model(cfg)
        measured = np.array([fk(model, np.array(q))[:3, 3] for _, q in pts])
    else:
        cam = calibration.load_camera(args.camera)
        T = calibration.load_handeye(args.handeye).T_base_camera
        measured = chk.on_plane(cam, T, np.array([p for _, p in pts]), float(cfg.tray.origin[2]))
    fr = tray.fit(cells, measured, cfg.tray.pitch)
    tray.save(Path(args.out), fr, note=f"python -m calib tray: {len(pts)} {kind} points of {args.points}")
    print(f"tray: origin {np.round(fr.origin, 4).tolist()} m, yaw {math.degrees(fr.yaw):.2f}°, "
          f"reference points within {1e3 * fr.residuals_m.max():.2f} mm")
    print(f"cell.toml: layout.tray.origin = {np.round(fr.origin, 4).tolist()}, layout.tray.yaw = {fr.yaw:.5f}")
    print(f"wrote {args.out}")
    return 0


# ---- check ---------------------------------------------------------------------------------------------

def cmd_check(args: argparse.Namespace) -> int:
    if args.samples:
        cfg = _cfg(args)
        _, _, samples, res, predicted = _solve_handeye(args, Path(args.samples), cfg)
        he = calibration.load_handeye(args.handeye)
        r = handeye.residuals(samples, calibration.load_camera(args.camera), he.T_base_camera, res.best.T_tool_board)
        print("\n".join(check.sample_lines(samples, r)))
        print(f"RMS {1e3 * r.rms_m:.3f} mm, {math.degrees(r.rms_rad):.4f}°, {r.rms_px:.3f} px; predicted grasp "
              f"error from calibration at the pick zone {1e3 * predicted:.2f} mm (from these samples)")
    v = check.verify(args.camera, args.handeye)
    print(v.line())
    return 0 if v.ok else 1


# ---- the twin ------------------------------------------------------------------------------------------

def cmd_sim(args: argparse.Namespace) -> int:
    from app.sim import truth
    from calib import simulate

    work = Path(args.workdir)
    views = work / "views"
    if work.exists() and any(work.iterdir()):
        raise UsageError(f"calib sim: {work} exists and is not empty; choose a new folder")
    print(f"rendering {args.views} intrinsics views through the twin's true camera", file=sys.stderr)
    simulate.write_views(views, truth.CAMERA, parse(truth.INTRINSICS_BOARD), args.views, args.seed)
    base = ["--config", args.config] if args.config else []
    rc = main([*base, "intrinsics", "--images", str(views), "--board", truth.INTRINSICS_BOARD,
               "-o", args.camera_out, "--picture", str(work / "coverage.png")])
    if rc:
        return rc
    # The poses are planned from the camera mount as designed, as a technician's first calibration is.
    guess = work / "design_handeye.yaml"
    calibration.save_handeye(guess, calibration.HandEye(truth.NOMINAL_T_BASE_CAMERA), note="the design's camera mount")
    return main([*base, "handeye", "--auto", "--sim", "--samples", str(work / "samples"), "--n", str(args.samples),
                 "--seed", str(args.seed), "--camera", args.camera_out, "--guess", str(guess),
                 "-o", args.handeye_out])


# ---- parser --------------------------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="calib", description="Calibration of the cell's camera, hand–eye, belt and tray")
    p.add_argument("--config", help="cell configuration (TOML); default: the shipped app/cell.toml")
    sub = p.add_subparsers(dest="cmd", required=True, parser_class=OneLineParser)
    cam_default, he_default = str(calibration.DEFAULT_CAMERA), str(calibration.DEFAULT_HANDEYE)

    s = sub.add_parser("intrinsics", help="camera intrinsics from views of a board")
    src = s.add_mutually_exclusive_group(required=True)
    src.add_argument("--images", help="folder of views (with --camera live: where the views taken are kept)")
    src.add_argument("--camera", choices=("live",), help="take the views from the camera")
    s.add_argument("--board", required=True,
                   help="chessboard:COLSxROWS:SQUARE_M | charuco:COLSxROWS:SQUARE_M:MARKER_M:DICT")
    s.add_argument("-o", "--out", required=True)
    s.add_argument("--picture", help="the detected corners and coverage (default OUT_coverage.png)")
    s.add_argument("--name", default="letmc520", help="camera_name in the file")
    s.add_argument("--free-k3", action="store_true", help="also fit k3 (with many views covering the corners)")
    s.add_argument("--device", type=int, default=0, help="live: the video device number")
    s.add_argument("--views", type=int, default=20, help="live: how many views to take")
    s.add_argument("--nominal", default=cam_default, help="live: a camera file giving the image size")
    s.set_defaults(func=cmd_intrinsics)

    s = sub.add_parser("handeye", help="eye-to-hand: the camera's pose in the base frame")
    s.add_argument("--samples", help="folder of samples: images and samples.yaml (joints, board)")
    s.add_argument("--board", help="board spec (default: samples.yaml's)")
    s.add_argument("--camera", default=cam_default, help="camera intrinsics file")
    s.add_argument("-o", "--out", default=he_default)
    s.add_argument("--auto", action="store_true", help="the arm takes the samples through a generated pose set")
    s.add_argument("--sim", action="store_true", help="--auto on the twin: the simulated arm, its true camera")
    s.add_argument("--n", type=int, default=20, help="--auto: how many samples")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--guess", default=he_default, help="--auto: a hand–eye file roughly right, to plan the poses")
    s.add_argument("--device", type=int, default=0, help="--auto: the video device number")
    s.set_defaults(func=cmd_handeye)

    s = sub.add_parser("plane", help="the belt plane from a board laid on the belt")
    s.add_argument("--images", required=True)
    s.add_argument("--board", required=True)
    s.add_argument("--thickness", type=float, default=0.0, help="of the board (m): its face above the belt")
    s.add_argument("--camera", default=cam_default)
    s.add_argument("--handeye", default=he_default)
    s.add_argument("-o", "--out", default=str(calibration.CALIB_DIR / "plane.yaml"))
    s.set_defaults(func=cmd_plane)

    s = sub.add_parser("tray", help="the tray frame from touched or seen cell centres")
    s.add_argument("--points", required=True, help="YAML: touched: [{cell, q}] or seen: [{cell, pixel}]")
    s.add_argument("--camera", default=cam_default)
    s.add_argument("--handeye", default=he_default)
    s.add_argument("-o", "--out", default=str(calibration.CALIB_DIR / "tray.yaml"))
    s.set_defaults(func=cmd_tray)

    s = sub.add_parser("check", help="residuals, predicted grasp error, verdict (exit 1 when refused)")
    s.add_argument("--camera", default=cam_default)
    s.add_argument("--handeye", default=he_default)
    s.add_argument("--samples", help="hand–eye samples: every sample's residual with these files")
    s.add_argument("--board")
    s.set_defaults(func=cmd_check)

    s = sub.add_parser("sim", help="calibrate the twin: render views in its truth and run the calibration")
    s.add_argument("--workdir", default="out/calib-sim", help="where the rendered views and samples go")
    s.add_argument("--views", type=int, default=20)
    s.add_argument("--samples", type=int, default=20)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--camera-out", default=cam_default)
    s.add_argument("--handeye-out", default=he_default)
    s.set_defaults(func=cmd_sim)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        args = build_parser().parse_args(argv)
        for opt in ("out", "picture"):  # before the work: a calibration is not lost for want of a folder
            if getattr(args, opt, None):
                check_writable(args.__dict__[opt], f"calib {args.cmd}: --{opt}")
        return args.func(args)
    except OutputError as e:
        print(str(e), file=sys.stderr)
        return 2
    except UsageError as e:
        print(str(e), file=sys.stderr)
        return 2
    except (CalibrationFailed, CalibrationError, BoardError, CameraError) as e:
        print(f"calib: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
