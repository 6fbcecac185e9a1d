"""kinfuse: room-scale body tracking with several Azure Kinect (and compatible) RGB-D sensors."""

__version__ = "0.1.0"

import os as _os  # noqa: E402
import sys as _sys  # noqa: E402


def _run_as_the_program() -> bool:
    """`kinfuse ...` (the console script) or `python -m kinfuse ...`."""
    argv = getattr(_sys, "orig_argv", [])
    as_module = any(a == "-m" and b.split(".")[0] == "kinfuse"
                    for a, b in zip(argv, argv[1:], strict=False))
    return as_module or _os.path.basename(_sys.argv[0]) == "kinfuse"


if _run_as_the_program():
    # Run as the program: until kinfuse.cli.signals takes over (its imports take a few tenths
    # of a second), a signal ends the process with its exit status and one line, not a
    # traceback from inside an import. Nothing is open yet. Library users are left alone.
    import select as _select
    import signal as _signal

    def _early_signal(signum, frame):
        try:
            if _select.select([], [2], [], 0)[1]:
                _os.write(2, f"error: interrupted ({_signal.Signals(signum).name})\n".encode())
        finally:
            _os._exit(128 + signum)

    for _s in (_signal.SIGINT, _signal.SIGTERM, _signal.SIGHUP):
        _signal.signal(_s, _early_signal)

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
