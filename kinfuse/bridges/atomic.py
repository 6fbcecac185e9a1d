"""Atomic outputs for writers that want a path (ezc3d, bvhio) and for directories of files.

kinfuse.io.output.Output is the one atomic writer for file objects; ezc3d and bvhio open the
path themselves, so they are given a temporary name beside the target (created exclusively by
mkstemp), fsynced and renamed over the target when the writer returned, removed when it raised.
A directory output (one file per person) that does not exist yet is built under a temporary
name and renamed into place whole, so an interrupted export never leaves half the people.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile

from kinfuse.errors import OutputError, UsageError
from kinfuse.io.output import PARTIAL, check_target


def check_file_target(path: str) -> str:
    """The directory a file output goes in, or a UsageError (also for a directory that cannot
    be written to: checked here so that nothing is computed for an output that cannot be)."""
    parent, direct = check_target(path)
    if direct:
        raise UsageError(f"{path}: not a regular file; give a file name")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise UsageError(f"{path}: cannot write in {parent} (permission denied)")
    return parent


def check_dir_target(path: str) -> None:
    """OUT for one file per person: an existing directory, or a new name in one (UsageError)."""
    if path in ("", "-"):
        raise UsageError("give a directory for the per-person files (-o DIR)")
    if os.path.exists(path) and not os.path.isdir(path):
        raise UsageError(f"{path}: exists and is not a directory (trc and bvh write one file per "
                         "person into a directory)")
    parent = path if os.path.isdir(path) else (os.path.dirname(os.path.normpath(path)) or ".")
    if not os.path.isdir(parent):
        raise UsageError(f"{path}: directory {parent} does not exist (create it first)")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise UsageError(f"{path}: cannot write in {parent} (permission denied)")


def _fsync(path: str) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str, suffix: str = ""):
    """Yield a temporary file name beside `path` (ending in `suffix`: ezc3d adds ".c3d" to a
    name without it); on a clean exit it becomes `path`."""
    parent = check_file_target(path)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=PARTIAL + suffix,
                                   dir=parent)
    except OSError as e:  # a name too long, a read-only file system: nothing was made
        raise UsageError(f"{path}: cannot create ({e.strerror or type(e).__name__})") from None
    os.close(fd)
    try:
        yield tmp
        _fsync(tmp)
        mask = os.umask(0)
        os.umask(mask)
        os.chmod(tmp, 0o666 & ~mask)  # mkstemp's 0600: outputs are for everyone, as Output's
        os.replace(tmp, path)
    except OSError as e:
        _unlink(tmp)
        raise OutputError(f"{path}: cannot write ({e.strerror or type(e).__name__}); nothing "
                          "was kept") from None
    except BaseException:
        _unlink(tmp)
        raise


def _unlink(path: str) -> None:
    with contextlib.suppress(FileNotFoundError):
        os.unlink(path)


@contextlib.contextmanager
def atomic_dir(path: str):
    """Yield the directory to write the per-person files in: `path` itself when it exists (each
    file is then atomic on its own), else a temporary one renamed to `path` on a clean exit."""
    check_dir_target(path)
    if os.path.isdir(path):
        yield path
        return
    parent = os.path.dirname(os.path.normpath(path)) or "."
    try:
        tmp = tempfile.mkdtemp(prefix=f".{os.path.basename(os.path.normpath(path))}.",
                               suffix=PARTIAL, dir=parent)
    except OSError as e:
        raise UsageError(f"{path}: cannot create ({e.strerror or type(e).__name__})") from None
    try:
        yield tmp
        mask = os.umask(0)
        os.umask(mask)
        os.chmod(tmp, 0o777 & ~mask)
        os.rename(tmp, path)
    except OSError as e:
        shutil.rmtree(tmp, ignore_errors=True)
        raise OutputError(f"{path}: cannot write ({e.strerror or type(e).__name__}); nothing "
                          "was kept") from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
