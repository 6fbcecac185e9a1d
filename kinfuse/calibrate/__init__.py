"""`kinfuse calibrate`: every sensor's pose in one world frame, from skeletons, depth (ICP), a
checkerboard or measured poses. See api.calibrate."""

from kinfuse.calibrate.api import METHODS, CalibrationResult, calibrate

__all__ = ["METHODS", "CalibrationResult", "calibrate"]
