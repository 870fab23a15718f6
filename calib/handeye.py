"""Eye-to-hand calibration: the fixed camera's pose in the arm's base frame, from views of a board held by
the gripper.

A sample is an image and the joint state it was taken at: FK gives T_base_tool, solvePnP gives
T_camera_board. Both unknowns are rigid: T_base_camera and the board's mount T_tool_board. OpenCV solves
them two ways, and we run every method of both:
- calibrateRobotWorldHandEye (Shah, Li): T_camera_board·T_board_tool = T_camera_base·T_base_tool;
- calibrateHandEye (Tsai, Park, Horaud, Andreff, Daniilidis) with the arm's motions inverted (its
  eye-to-hand use): T_base_camera directly, the mount then averaged over the samples.
Each method's result is scored by its residuals: every corner of every sample seen through the chain
camera ← base ← tool ← board, in pixels, and in millimetres in the base frame. The best seeds a
refinement of both transforms on the corners' reprojection error (the measurement itself), whose
covariance says how well the samples determine the camera's pose.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from app import transforms
from app.calibration import CameraInfo
from app.files import write_atomic
from calib.board import Board, BoardError, Detection, parse
from calib.intrinsics import CalibrationFailed, read_yaml

MIN_SAMPLES = 6
RECOMMENDED_SAMPLES = 15
MIN_TURN_DEG = 5.0  # relative rotations smaller than this say nothing about the rotation axis
DEGENERATE_RATIO = 0.15  # second / first singular value of the rotation axes below this: one axis only

HANDEYE_METHODS = {"tsai": cv2.CALIB_HAND_EYE_TSAI, "park": cv2.CALIB_HAND_EYE_PARK,
                   "horaud": cv2.CALIB_HAND_EYE_HORAUD, "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
                   "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS}
ROBOT_WORLD_METHODS = {"shah": cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH, "li": cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI}


@dataclass(frozen=True)
class Sample:
    name: str
    q: np.ndarray  # joint state (rad)
    T_base_tool: np.ndarray
    detection: Detection
    T_camera_board: np.ndarray  # from solvePnP


@dataclass(frozen=True)
class Residuals:
    """Per sample: RMS corner error in the base frame (m), rotation error (rad), reprojection RMS (px)."""

    position_m: np.ndarray
    rotation_rad: np.ndarray
    reprojection_px: np.ndarray

    @property
    def rms_m(self) -> float:
        return float(np.sqrt(np.mean(self.position_m ** 2)))

    @property
    def rms_rad(self) -> float:
        return float(np.sqrt(np.mean(self.rotation_rad ** 2)))

    @property
    def rms_px(self) -> float:
        return float(np.sqrt(np.mean(self.reprojection_px ** 2)))


@dataclass(frozen=True)
class Solution:
    method: str
    T_base_camera: np.ndarray
    T_tool_board: np.ndarray
    residuals: Residuals


@dataclass(frozen=True)
class HandEyeResult:
    best: Solution
    solutions: list[Solution]  # every method, the refinement last
    covariance: np.ndarray  # 6×6 of T_base_camera's local (rotation, translation) parameters
    sigma_px: float  # corner noise the refinement's residuals show


# ---- samples -------------------------------------------------------------------------------------------

def read_samples_file(folder: Path) -> tuple[str | None, list[tuple[str, np.ndarray]]]:
    """samples.yaml of a samples folder: the board spec (optional) and (image name, joints) per sample."""
    path = folder / "samples.yaml"
    if not folder.is_dir():
        raise CalibrationFailed(f"{folder}: not a folder of samples")
    data = read_yaml(path, "a samples folder holds samples.yaml (board, and per sample an image and the "
                           "joints q in rad)")
    if not isinstance(data, dict) or not isinstance(data.get("samples"), list):
        raise CalibrationFailed(f"{path}: key 'samples': expected a list of {{image: FILE, q: [6 joints, rad]}}")
    out = []
    for i, s in enumerate(data["samples"]):
        q = s.get("q") if isinstance(s, dict) else None
        if not isinstance(s, dict) or not isinstance(s.get("image"), str) or not isinstance(q, list) \
                or len(q) != 6 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in q):
            raise CalibrationFailed(f"{path}: key 'samples[{i}]': expected {{image: FILE, q: [6 finite joints, rad]}}")
        out.append((s["image"], np.array(q, dtype=float)))
    board = data.get("board")
    return (str(board) if board is not None else None), out


def write_samples_file(folder: Path, board: Board, samples: list[tuple[str, np.ndarray]]) -> None:
    data = {"board": board.spec, "samples": [{"image": n, "q": [float(v) for v in q]} for n, q in samples]}
    write_atomic(folder / "samples.yaml", yaml.safe_dump(data, sort_keys=False))


def board_of(folder: Path, spec: str | None) -> Board:
    """The board: from --board, else from samples.yaml."""
    file_spec, _ = read_samples_file(folder)
    spec = spec or file_spec
    if spec is None:
        raise CalibrationFailed(f"{folder / 'samples.yaml'}: no 'board' key: give --board SPEC")
    try:
        return parse(spec)
    except BoardError as e:
        raise CalibrationFailed(str(e)) from None


def pose_of(board: Board, det: Detection, cam: CameraInfo) -> np.ndarray:
    """T_camera_board by solvePnP (IPPE for a plane, then Levenberg–Marquardt)."""
    obj, px = det.object_points.astype(np.float64), det.pixels.astype(np.float64)
    ok, rvec, tvec = cv2.solvePnP(obj, px, cam.K, cam.D, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        ok, rvec, tvec = cv2.solvePnP(obj, px, cam.K, cam.D)
    rvec, tvec = cv2.solvePnPRefineLM(obj, px, cam.K, cam.D, rvec, tvec)
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.ravel()
    return T


def load_samples(folder: Path, board: Board, cam: CameraInfo, fk_of,
                 progress: bool = True) -> tuple[list[Sample], list[str]]:
    """Every sample of a folder with the board found in it, and the names of those without it."""
    _, entries = read_samples_file(folder)
    if board.half_turn_ambiguous:
        raise CalibrationFailed(f"board '{board.spec}' looks the same turned by 180°, so its pose is ambiguous: "
                                "use a chessboard with cols + rows odd (e.g. 9x6) or a ChArUco board")
    samples, missing = [], []
    for i, (name, q) in enumerate(entries, 1):
        img = cv2.imread(str(folder / name), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise CalibrationFailed(f"{folder / name}: not a readable image")
        if (img.shape[1], img.shape[0]) != (cam.width, cam.height):
            raise CalibrationFailed(f"{folder / name}: {img.shape[1]}x{img.shape[0]} px, the camera file is "
                                    f"{cam.width}x{cam.height}: use the intrinsics of this camera and resolution")
        det = board.detect(img)
        if progress:
            sys.stderr.write(f"\rsample {i}/{len(entries)} {name}: "
                             f"{'no board' if det is None else f'{len(det.ids)} corners'}   ")
        if det is None:
            missing.append(name)
            continue
        samples.append(Sample(name, q, fk_of(q), det, pose_of(board, det, cam)))
    if progress:
        sys.stderr.write("\n")
    return samples, missing


# ---- degeneracy ----------------------------------------------------------------------------------------

def rotation_axes_problem(T_base_tool: list[np.ndarray]) -> str | None:
    """Why these tool poses cannot determine a hand–eye calibration, or None.

    Every relative rotation between two samples turns about one axis; the rotation part of AX = XB is
    fixed only if those axes span at least two directions. They are weighted by their angle (a small turn
    has a poorly defined axis) and their spread measured by the singular values of the stack.
    """
    axes = []
    for i in range(len(T_base_tool)):
        for j in range(i + 1, len(T_base_tool)):
            rv = Rotation.from_matrix(T_base_tool[i][:3, :3].T @ T_base_tool[j][:3, :3]).as_rotvec()
            if np.linalg.norm(rv) > math.radians(MIN_TURN_DEG):
                axes.append(rv)
    if len(axes) < 2:
        return (f"the board turned less than {MIN_TURN_DEG:.0f}° between the samples: the rotation cannot be "
                "calibrated; turn the board 20-40° about different axes between samples")
    a = np.array(axes)
    # The sign of an axis is arbitrary for the spread: use the second-moment matrix.
    s = np.sqrt(np.linalg.eigvalsh(a.T @ a / len(a)))[::-1]
    if s[1] < DEGENERATE_RATIO * s[0]:
        u = np.linalg.eigh(a.T @ a)[1][:, -1]
        return ("degenerate motions: every rotation between samples is about one axis (tool frame "
                f"[{u[0]:.2f}, {u[1]:.2f}, {u[2]:.2f}]); the camera's pose along it cannot be found. "
                "Add samples that tilt the board about other axes (e.g. python -m calib handeye --auto)")
    return None


# ---- solving -------------------------------------------------------------------------------------------

def _split(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return T[:3, :3].copy(), T[:3, 3].reshape(3, 1).copy()


def _join(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, np.asarray(t).ravel()
    return T


def _mean_transform(Ts: list[np.ndarray]) -> np.ndarray:
    R = Rotation.from_matrix(np.array([T[:3, :3] for T in Ts])).mean().as_matrix()
    return _join(R, np.mean([T[:3, 3] for T in Ts], axis=0))


def residuals(samples: list[Sample], cam: CameraInfo, T_base_camera: np.ndarray, T_tool_board: np.ndarray) -> Residuals:
    pos, rot, rep = [], [], []
    T_camera_base = transforms.inverse(T_base_camera)
    for s in samples:
        by_camera = T_base_camera @ s.T_camera_board
        by_arm = s.T_base_tool @ T_tool_board
        P = s.detection.object_points
        d = (P @ by_camera[:3, :3].T + by_camera[:3, 3]) - (P @ by_arm[:3, :3].T + by_arm[:3, 3])
        pos.append(math.sqrt(float(np.mean(np.sum(d * d, axis=1)))))
        rot.append(transforms.rotation_angle(by_camera[:3, :3].T @ by_arm[:3, :3]))
        T_cb = T_camera_base @ by_arm
        px = cam.project(P @ T_cb[:3, :3].T + T_cb[:3, 3])
        rep.append(math.sqrt(float(np.mean(np.sum((px - s.detection.pixels) ** 2, axis=1)))))
    return Residuals(np.array(pos), np.array(rot), np.array(rep))


def opencv_solutions(samples: list[Sample], cam: CameraInfo) -> list[Solution]:
    """Every method of both OpenCV solvers, each with its residuals."""
    tool = [_split(s.T_base_tool) for s in samples]
    tool_inv = [_split(transforms.inverse(s.T_base_tool)) for s in samples]
    board = [_split(s.T_camera_board) for s in samples]
    out = []
    for name, flag in ROBOT_WORLD_METHODS.items():
        R_bt, t_bt, R_cb, t_cb = cv2.calibrateRobotWorldHandEye(
            [b[0] for b in board], [b[1] for b in board], [t[0] for t in tool], [t[1] for t in tool], method=flag)
        T_base_camera = transforms.inverse(_join(R_cb, t_cb))
        T_tool_board = transforms.inverse(_join(R_bt, t_bt))
        out.append(Solution(name, T_base_camera, T_tool_board, residuals(samples, cam, T_base_camera, T_tool_board)))
    for name, flag in HANDEYE_METHODS.items():
        R, t = cv2.calibrateHandEye([ti[0] for ti in tool_inv], [ti[1] for ti in tool_inv],
                                    [b[0] for b in board], [b[1] for b in board], method=flag)
        T_base_camera = _join(R, t)
        if not np.all(np.isfinite(T_base_camera)):
            continue
        T_tool_board = _mean_transform([transforms.inverse(s.T_base_tool) @ T_base_camera @ s.T_camera_board
                                        for s in samples])
        out.append(Solution(name, T_base_camera, T_tool_board, residuals(samples, cam, T_base_camera, T_tool_board)))
    return out


def _local(T: np.ndarray, d: np.ndarray) -> np.ndarray:
    """T moved by a local step d = (rotation vector, translation) in its own frame."""
    step = np.eye(4)
    step[:3, :3] = Rotation.from_rotvec(d[:3]).as_matrix()
    step[:3, 3] = d[3:]
    return T @ step


def refine(samples: list[Sample], cam: CameraInfo, T_base_camera: np.ndarray, T_tool_board: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Both transforms on the corners' reprojection error: (T_base_camera, T_tool_board, the 6×6 covariance
    of T_base_camera's local parameters, the residuals' σ in px)."""
    P = [s.detection.object_points for s in samples]
    seen = np.concatenate([s.detection.pixels for s in samples])

    def chain(x: np.ndarray) -> np.ndarray:
        T_camera_base = transforms.inverse(_local(T_base_camera, x[:6]))
        T_tb = _local(T_tool_board, x[6:])
        out = []
        for s, p in zip(samples, P, strict=True):
            T = T_camera_base @ s.T_base_tool @ T_tb
            out.append(cam.project(p @ T[:3, :3].T + T[:3, 3]))
        return (np.concatenate(out) - seen).ravel()

    sol = least_squares(chain, np.zeros(12), method="lm", x_scale=np.r_[np.full(3, 1e-3), np.full(3, 1e-3),
                                                                        np.full(3, 1e-3), np.full(3, 1e-3)])
    J = sol.jac
    dof = max(len(sol.fun) - 12, 1)
    sigma2 = float(sol.fun @ sol.fun) / dof
    cov = np.linalg.pinv(J.T @ J) * sigma2
    # The 6 parameters of T_base_camera, re-expressed about the refined estimate (the step is small: the
    # linearisation at the start is the same to first order).
    return _local(T_base_camera, sol.x[:6]), _local(T_tool_board, sol.x[6:]), cov[:6, :6], math.sqrt(sigma2)


def solve(samples: list[Sample], cam: CameraInfo) -> HandEyeResult:
    # Motions about one axis stay degenerate however many samples are added: say so first.
    problem = rotation_axes_problem([s.T_base_tool for s in samples]) if len(samples) > 1 else None
    if problem:
        raise CalibrationFailed(problem)
    if len(samples) < MIN_SAMPLES:
        raise CalibrationFailed(f"the board was found in {len(samples)} sample(s), at least {MIN_SAMPLES} are needed "
                                f"({RECOMMENDED_SAMPLES} or more for 1 mm): take more samples")
    sols = opencv_solutions(samples, cam)
    if not sols:
        raise CalibrationFailed("no hand–eye method found a solution: check the joints belong to the images")
    seed = min(sols, key=lambda s: s.residuals.rms_px)
    T_bc, T_tb, cov, sigma = refine(samples, cam, seed.T_base_camera, seed.T_tool_board)
    refined = Solution(f"refined ({seed.method})", T_bc, T_tb, residuals(samples, cam, T_bc, T_tb))
    sols.append(refined)
    best = min(sols, key=lambda s: s.residuals.rms_px)
    return HandEyeResult(best, sols, cov, sigma)


def table(result: HandEyeResult) -> str:
    """The methods' residuals, one line each, the kept one marked."""
    lines = [f"{'method':<22} {'RMS mm':>8} {'max mm':>8} {'RMS deg':>8} {'RMS px':>8}"]
    for s in result.solutions:
        r = s.residuals
        mark = "*" if s is result.best else " "
        lines.append(f"{s.method:<21}{mark} {1e3 * r.rms_m:8.3f} {1e3 * r.position_m.max():8.3f} "
                     f"{math.degrees(r.rms_rad):8.4f} {r.rms_px:8.3f}")
    lines.append("* kept (smallest reprojection residual)")
    return "\n".join(lines)
