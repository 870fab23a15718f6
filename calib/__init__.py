"""Calibration of the cell: python -m calib … (camera intrinsics, eye-to-hand hand–eye, belt plane, tray).

The files it writes live here by default (camera.yaml, handeye.yaml) and are read through app.calibration.
"""
