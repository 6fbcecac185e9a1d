"""kinfuse: room-scale body tracking with several Azure Kinect (and compatible) RGB-D sensors."""

__version__ = "0.1.0"

from kinfuse.errors import CalibrationError, FormatError, KinfuseError  # noqa: E402
from kinfuse.skeleton import K4ABT32, KINECT_V2_25, BodyFrame, Confidence  # noqa: E402

__all__ = [
    "__version__", "BodyFrame", "CalibrationError", "Confidence", "FormatError", "K4ABT32",
    "KINECT_V2_25", "KinfuseError",
]
