"""The twin's truth: the camera and mounts as they really are, which the calibration has to find.

The shipped calibration files are what `python -m calib sim` measured of this truth, so the twin sees
through the true camera while the cell computes with its calibrated estimate, as on a real line. The
offsets from the nominal design are the size a careful mechanical assembly leaves: a few pixels of
principal point, a few tenths of a percent of focal length, a millimetre or two and a fraction of a degree
in the camera's mount.
"""

from __future__ import annotations

import math

import numpy as np

from app import transforms
from app.calibration import CameraInfo

# Nominal design: camera 0.6 m above the belt (0.2 m), looking straight down, image x along the belt.
NOMINAL_T_BASE_CAMERA = transforms.make([0.0, 0.32, 0.8], (math.pi, 0.0, 0.0))

CAMERA = CameraInfo(
    width=1280, height=1024,
    K=np.array([[1103.2, 0.0, 643.1], [0.0, 1098.7, 509.4], [0.0, 0.0, 1.0]]),
    D=np.array([-0.052, 0.021, 0.0004, -0.0003, 0.0]),
    name="letmc520",
)

# The camera as mounted: 1.4 mm, -1.2 mm, 1.1 mm off and turned by about 0.2° from the design.
T_BASE_CAMERA = NOMINAL_T_BASE_CAMERA @ transforms.make([0.0014, -0.0012, 0.0011],
                                                        np.radians([0.15, -0.12, 0.08]))

# The calibration board's bracket as built (the drawing is calib.poses.BRACKET): 0.8 mm and 0.3° off.
T_TOOL_BOARD = transforms.make([0.0506, -0.0621, 0.0104], np.radians([0.2, -0.15, 0.1]))

# The boards the twin's technician prints: one for the intrinsics, a smaller one on the bracket.
INTRINSICS_BOARD = "chessboard:9x6:0.03"
HANDEYE_BOARD = "chessboard:9x6:0.025"
