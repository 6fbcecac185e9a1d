"""Exceptions: one base, one subclass per area. Only the CLI entry point catches them."""


class KinfuseError(Exception):
    """Base of every error kinfuse raises on purpose. `exit_code` is what the CLI exits with."""

    exit_code = 1


class UsageError(KinfuseError):
    """Bad input from the user: wrong options, missing files."""

    exit_code = 2


class FormatError(KinfuseError):
    """A file that cannot be read as what it claims to be. Names the file and the place."""

    exit_code = 2

    def __init__(self, path, where: str | None, expected: str):
        self.path = str(path)
        self.where = where
        self.expected = expected
        place = f"{self.path}:{where}" if where else self.path
        super().__init__(f"{place}: {expected}")

    def __reduce__(self):  # its __init__ takes the parts, so it pickles as them
        return type(self), (self.path, self.where, self.expected)


class CalibrationError(KinfuseError):
    """Calibration could not produce trustworthy extrinsics; says what to record instead."""


class CalibrationInputError(CalibrationError):
    """The streams cannot be calibrated as given (no co-visible person, a time offset, mirrored
    or broken streams): bad input, says what to record or fix."""

    exit_code = 2


class RecordError(KinfuseError):
    """Recording failed: device, disk or simulator trouble."""


class OutputError(KinfuseError):
    """An output could not be written (disk full, I/O error); names the file and the reason."""


class ScoreError(KinfuseError):
    """A comparison with ground truth that compared nothing (no frame on the truth's clock)."""


class DependencyError(KinfuseError):
    """An optional dependency (pyk4a, the body tracking SDK, ...) is missing."""
