"""Calibration boards: the spec a technician types, the board's corner coordinates, detection in an image.

Specs (SI units):
- `chessboard:COLSxROWS:SQUARE_M`: COLS × ROWS inner corners (as OpenCV counts them), squares SQUARE_M wide;
- `charuco:COLSxROWS:SQUARE_M:MARKER_M:DICT`: COLS × ROWS squares, ArUco markers MARKER_M wide from the
  dictionary DICT (e.g. DICT_5X5_100, or 5X5_100), in OpenCV's layout.

The board frame: x along the columns, y along the rows, z into the board (away from the printed face), so
a camera facing the print sees z pointing away from it. Chessboard: origin at the first inner corner, the
square diagonally outside it dark. ChArUco: origin at the outer corner of the first square (OpenCV's).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import cv2
import numpy as np

from app.errors import CellError


class BoardError(CellError, ValueError):
    """A board spec that cannot be used; the message says what was expected."""


@dataclass(frozen=True)
class Detection:
    """The corners found in one image: pixels (N, 2), their ids (N,) and board coordinates (N, 3)."""

    pixels: np.ndarray
    ids: np.ndarray
    object_points: np.ndarray


@dataclass(frozen=True)
class Board:
    kind: str  # "chessboard" | "charuco"
    cols: int
    rows: int
    square: float
    marker: float = 0.0
    dictionary: str = ""

    @property
    def spec(self) -> str:
        base = f"{self.kind}:{self.cols}x{self.rows}:{self.square:g}"
        return base if self.kind == "chessboard" else f"{base}:{self.marker:g}:{self.dictionary}"

    @property
    def n_corners(self) -> int:
        return self.cols * self.rows if self.kind == "chessboard" else (self.cols - 1) * (self.rows - 1)

    @property
    def min_corners(self) -> int:
        """Corners a view needs: the whole grid for a chessboard, a good part of it for ChArUco."""
        return self.n_corners if self.kind == "chessboard" else max(6, self.n_corners // 3)

    @property
    def half_turn_ambiguous(self) -> bool:
        """A chessboard that looks the same turned by 180° (cols + rows even, or square): its corner order
        in an image cannot be told from its turned copy, so poses of it are ambiguous."""
        return self.kind == "chessboard" and (self.cols == self.rows or (self.cols + self.rows) % 2 == 0)

    def all_object_points(self) -> np.ndarray:
        """Board coordinates (m) of every corner, in id order, (n_corners, 3)."""
        if self.kind == "charuco":
            return np.asarray(self._charuco().getChessboardCorners(), dtype=np.float64).reshape(-1, 3)
        c, r = np.meshgrid(np.arange(self.cols), np.arange(self.rows))
        return np.stack([c.ravel() * self.square, r.ravel() * self.square, np.zeros(c.size)], axis=1)

    def extent(self) -> tuple[float, float, float, float]:
        """x0, y0, x1, y1 (m): the printed sheet in the board frame, a white margin of one square included."""
        s = self.square
        if self.kind == "chessboard":
            return -2 * s, -2 * s, (self.cols + 1) * s, (self.rows + 1) * s
        return -s, -s, (self.cols + 1) * s, (self.rows + 1) * s

    def texture(self, px_per_m: float) -> tuple[np.ndarray, float, float]:
        """The printed sheet as a grey image at px_per_m, and the board coordinates (x0, y0) of its
        top-left pixel's corner: texture pixel (u, v) covers board x = x0 + u / px_per_m."""
        x0, y0, x1, y1 = self.extent()
        w, h = int(round((x1 - x0) * px_per_m)), int(round((y1 - y0) * px_per_m))
        if self.kind == "chessboard":
            xs = x0 + (np.arange(w) + 0.5) / px_per_m
            ys = y0 + (np.arange(h) + 0.5) / px_per_m
            i = np.floor(xs / self.square).astype(int)
            j = np.floor(ys / self.square).astype(int)
            inside_x = (i >= -1) & (i <= self.cols - 1)
            inside_y = (j >= -1) & (j <= self.rows - 1)
            dark = ((i[None, :] + j[:, None]) % 2 == 0) & inside_x[None, :] & inside_y[:, None]
            return np.where(dark, 0, 255).astype(np.uint8), x0, y0
        s = self.square
        inner = self._charuco().generateImage((int(round(self.cols * s * px_per_m)),
                                               int(round(self.rows * s * px_per_m))), marginSize=0)
        out = np.full((h, w), 255, np.uint8)
        m = int(round(s * px_per_m))
        out[m:m + inner.shape[0], m:m + inner.shape[1]] = inner
        return out, x0, y0

    def detect(self, grey: np.ndarray) -> Detection | None:
        """The board's corners in a grey image (sub-pixel), or None where too few were found."""
        if grey.ndim == 3:
            grey = cv2.cvtColor(grey, cv2.COLOR_BGR2GRAY)
        if self.kind == "charuco":
            return self._detect_charuco(grey)
        return self._detect_chessboard(grey)

    def _detect_chessboard(self, grey: np.ndarray) -> Detection | None:
        size = (self.cols, self.rows)
        found, corners = cv2.findChessboardCornersSB(grey, size, flags=cv2.CALIB_CB_NORMALIZE_IMAGE
                                                     | cv2.CALIB_CB_ACCURACY)
        if not found:
            found, corners = cv2.findChessboardCorners(grey, size, flags=cv2.CALIB_CB_ADAPTIVE_THRESH
                                                       | cv2.CALIB_CB_NORMALIZE_IMAGE)
            if not found:
                return None
            spacing = float(np.median(np.linalg.norm(np.diff(corners.reshape(-1, 2), axis=0), axis=1)))
            win = int(np.clip(spacing / 4, 3, 11))
            corners = cv2.cornerSubPix(grey, corners, (win, win), (-1, -1),
                                       (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 0.001))
        px = self._canonical_order(grey, corners.reshape(-1, 2).astype(np.float64))
        ids = np.arange(self.n_corners)
        return Detection(px, ids, self.all_object_points())

    def _canonical_order(self, grey: np.ndarray, px: np.ndarray) -> np.ndarray:
        """The detector may start the grid at any of its four corners. Put it in the board's own order:
        seen from the print, x × y points into the board (a mirrored order fits no real view), and the
        square diagonally outside corner 0 is the dark one (where a half turn changes the colours)."""
        grid = px.reshape(self.rows, self.cols, 2)
        ex, ey = grid[0, 1] - grid[0, 0], grid[1, 0] - grid[0, 0]
        if ex[0] * ey[1] - ex[1] * ey[0] < 0:
            grid = grid[::-1]
        if (self.cols + self.rows) % 2 == 1:
            ex, ey = grid[0, 1] - grid[0, 0], grid[1, 0] - grid[0, 0]
            outside = _sample(grey, grid[0, 0] - 0.5 * ex - 0.5 * ey)
            beside = _sample(grey, grid[0, 0] + 0.5 * ex - 0.5 * ey)
            if outside > beside:
                grid = grid[::-1, ::-1]
        return grid.reshape(-1, 2).copy()

    def _detect_charuco(self, grey: np.ndarray) -> Detection | None:
        corners, ids, _, _ = cv2.aruco.CharucoDetector(self._charuco()).detectBoard(grey)
        if ids is None or len(ids) < self.min_corners:
            return None
        ids = ids.ravel().astype(int)
        obj = self.all_object_points()[ids]
        return Detection(corners.reshape(-1, 2).astype(np.float64), ids, obj)

    def _charuco(self):
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((self.cols, self.rows), self.square, self.marker, d)


def _sample(grey: np.ndarray, p: np.ndarray) -> float:
    """Mean grey level of a 3 × 3 patch around p (clipped to the image)."""
    h, w = grey.shape
    x, y = int(round(np.clip(p[0], 1, w - 2))), int(round(np.clip(p[1], 1, h - 2)))
    return float(grey[y - 1:y + 2, x - 1:x + 2].mean())


_SIZE = re.compile(r"^(\d+)x(\d+)$")


def _positive(text: str, what: str, spec: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise BoardError(f"board '{spec}': {what} must be a number in metres, got {text!r}") from None
    if not 0 < v < 10:
        raise BoardError(f"board '{spec}': {what} must be a positive length in metres, got {text!r}")
    return v


def parse(spec: str) -> Board:
    """A Board from 'chessboard:COLSxROWS:SQUARE_M' or 'charuco:COLSxROWS:SQUARE_M:MARKER_M:DICT'."""
    parts = spec.strip().split(":")
    kind = parts[0].lower()
    usage = "expected chessboard:COLSxROWS:SQUARE_M or charuco:COLSxROWS:SQUARE_M:MARKER_M:DICT"
    if kind not in ("chessboard", "charuco") or len(parts) != (3 if kind == "chessboard" else 5):
        raise BoardError(f"board '{spec}': {usage}")
    m = _SIZE.match(parts[1].lower())
    if not m:
        raise BoardError(f"board '{spec}': size must be COLSxROWS, e.g. 9x6, got {parts[1]!r}")
    cols, rows = int(m.group(1)), int(m.group(2))
    square = _positive(parts[2], "the square size", spec)
    if kind == "chessboard":
        if cols < 3 or rows < 3:
            raise BoardError(f"board '{spec}': a chessboard needs at least 3x3 inner corners")
        return Board("chessboard", cols, rows, square)
    if cols < 3 or rows < 3:
        raise BoardError(f"board '{spec}': a ChArUco board needs at least 3x3 squares")
    marker = _positive(parts[3], "the marker size", spec)
    if marker >= square:
        raise BoardError(f"board '{spec}': the marker ({marker:g} m) must be smaller than the square ({square:g} m)")
    name = parts[4].upper()
    name = name if name.startswith("DICT_") else "DICT_" + name
    if not hasattr(cv2.aruco, name) or not name[5].isdigit() and not name.startswith("DICT_ARUCO"):
        raise BoardError(f"board '{spec}': unknown ArUco dictionary {parts[4]!r} (e.g. DICT_5X5_100)")
    need = (cols * rows) // 2
    size = re.search(r"_(\d+)$", name)
    if size and int(size.group(1)) < need:
        raise BoardError(f"board '{spec}': {name} has {size.group(1)} markers, the board needs {need}")
    return Board("charuco", cols, rows, square, marker, name)
