"""kinfuse: room-scale body tracking with several Azure Kinect (and compatible) RGB-D sensors."""

__version__ = "0.1.0"

from kinfuse.errors import CalibrationError, FormatError, KinfuseError  # noqa: E402

# The skeleton types load numpy: imported on first use (PEP 562), so that `kinfuse --help`
# and `--version`, which import this package, do not pay for it.
_LAZY = {"BodyFrame", "Confidence", "K4ABT32", "KINECT_V2_25"}


def __getattr__(name: str):
    if name in _LAZY:
        from kinfuse import skeleton

        return getattr(skeleton, name)
    raise AttributeError(f"module 'kinfuse' has no attribute {name!r}")


__all__ = [
    "__version__", "BodyFrame", "CalibrationError", "Confidence", "FormatError", "K4ABT32",
    "KINECT_V2_25", "KinfuseError",
]
