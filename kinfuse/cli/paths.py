"""Every command's outputs checked before any work: one line and exit 2 (a UsageError) when an
output cannot be written, or when it is the same file as one of the command's inputs.

Why here, first: a calibration that fails after 4 s of work because `--report` names a missing
directory wastes the user's time, and an output that names an input replaces it (`fuse a b -o a`
overwrote its own body stream; `-o /dev/stdin` on a piped input deadlocked). "The same file" is
asked of the file system, not of the spelling: two names are one file when they have the same
device and inode (a symlink, `..`, a hard link, /dev/stdin for a piped `-`), or, for a name that
does not exist yet, the same real path. A directory among the inputs (a session) stands for
every file in it that a command reads (its files and those one level down, such as truth/).

Only the standard library and kinfuse.io.output's check of a single name: a refusal comes
before any heavy import (numpy, open3d, matplotlib).
"""

from __future__ import annotations

import os
import stat
import sys
from collections.abc import Iterable, Mapping

from kinfuse.errors import UsageError

MAX_DIR_FILES = 5000  # files of one input directory looked at; a session has a few dozen


def _identity(st: os.stat_result) -> tuple[int, int]:
    return st.st_dev, st.st_ino


def _stat(path: str) -> os.stat_result | None:
    try:
        return os.stat(path)
    except (OSError, ValueError):  # missing, a loop, a name too long, a NUL byte
        return None


def _real(path: str) -> str:
    try:
        return os.path.realpath(path)
    except (OSError, ValueError):
        return os.path.abspath(path)


def _is_device(st: os.stat_result) -> bool:
    """A character device (/dev/null, a terminal): writing there replaces nothing that is read."""
    return stat.S_ISCHR(st.st_mode)


def _written_beside(name: str) -> bool:
    """A file in a session directory that no command reads from it: what users write there
    (`calibrate session -o session/extrinsics.json --report session/calibration.png`), so
    that writing it again is not refused. (truth/ is read whole.)"""
    lower = name.lower()
    return lower.endswith(".png") or (lower.endswith(".json") and lower != "session.json")


class _Inputs:
    """Identities (device, inode) and real paths of everything a command reads, with the name
    the user gave for each."""

    def __init__(self):
        self.ids: dict[tuple[int, int], str] = {}
        self.reals: dict[str, str] = {}

    def add(self, given, stdin: bool = False) -> None:
        if given is None:
            return
        name = os.fspath(given)
        if name == "-" or stdin:
            try:
                st = os.fstat(0)
            except OSError:
                return
            if not _is_device(st):
                self.ids.setdefault(_identity(st), "stdin" if name == "-" else name)
            return
        if name == "":
            return
        self.reals.setdefault(_real(name), name)
        st = _stat(name)
        if st is None:
            return
        self.ids.setdefault(_identity(st), name)
        if stat.S_ISDIR(st.st_mode):
            self._walk(name)

    def _walk(self, top: str) -> None:
        """A directory's files and those of its subdirectories (a session's truth/)."""
        self._walk_one(top, top, subdirs=True)

    def _walk_one(self, folder: str, label: str, subdirs: bool = False) -> None:
        try:
            with os.scandir(folder) as it:
                entries = [e for _, e in zip(range(MAX_DIR_FILES), it, strict=False)]
        except OSError:
            return
        for e in entries:
            name = os.path.join(label, e.name)
            try:
                if e.is_dir():
                    if subdirs:
                        self._walk_one(e.path, name)
                elif e.is_file() and not (subdirs and _written_beside(e.name)):
                    self.ids.setdefault(_identity(e.stat()), name)
            except OSError:
                continue

    def same(self, name: str) -> str | None:
        """The input that `name` (an output) is, or None."""
        st = _stat(name)
        if st is not None:
            if _is_device(st):
                return None
            hit = self.ids.get(_identity(st))
            if hit is not None:
                return hit
        return self.reals.get(_real(name))


def _writable(option: str, name: str) -> None:
    """The output's own checks (kinfuse.io.output: a name, an existing parent directory), then
    whether this process may write there."""
    from kinfuse.io.output import check_target

    try:
        parent, direct = check_target(name)
    except UsageError as e:
        raise UsageError(f"{option} {e}") from None
    if direct:
        if not os.access(name, os.W_OK):
            raise UsageError(f"{option} {name}: cannot write to it (permission denied)")
        return
    if os.path.exists(name) and not os.access(name, os.W_OK) and not os.access(parent, os.W_OK):
        raise UsageError(f"{option} {name}: cannot replace it (permission denied)")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise UsageError(f"{option} {name}: cannot create files in {parent} (permission denied "
                         "or a read-only file system)")


def check_paths(outputs: Mapping[str, object], inputs: Iterable[object] = (), *,
                reads_stdin: bool = False, directory_output: str | None = None) -> None:
    """Refuse (UsageError) before any work: an output (option -> name; None: not given; "-":
    stdout) that cannot be written, or that is one of `inputs` (files or directories; "-" is
    stdin) or another output; stdout redirected into an input; a `directory_output` (record's
    session directory, option name) whose parent does not exist, or that holds an input."""
    seen = _Inputs()
    for given in inputs:
        seen.add(given)
    if reads_stdin:
        seen.add("-")
    written: dict[str, str] = {}  # real path -> option, across the outputs
    for option, value in outputs.items():
        if value is None:
            continue
        name = os.fspath(value)
        if name == "-":
            _check_stdout(seen)
            continue
        if option == directory_output:
            _check_directory(option, name, seen)
            continue
        if name and "\0" not in name:
            hit = seen.same(name)
            if hit is not None:
                what = "stdin" if hit == "stdin" else f"the input {hit}"
                raise UsageError(f"{option} {name}: is {what}; writing it would replace what is "
                                 "read (give another name)")
        _writable(option, name)
        st = _stat(name)
        if st is not None and _is_device(st):
            continue
        real = _real(name)
        if real in written:
            raise UsageError(f"{option} {name}: is also the {written[real]} output; give each "
                             "output its own name")
        written[real] = option
    if directory_output is None or outputs.get(directory_output) is None:
        _check_stdout(seen)


def _check_stdout(seen: _Inputs) -> None:
    """A stdout redirected into an input file (`>> a.jsonl`) would grow what is being read."""
    try:
        st = os.fstat(sys.stdout.fileno())
    except (OSError, ValueError, AttributeError):  # a test runner's buffer: no descriptor
        return
    if not stat.S_ISREG(st.st_mode):
        return
    hit = seen.ids.get(_identity(st))
    if hit is not None and hit != "stdin":
        raise UsageError(f"stdout is redirected into the input {hit}; write the output "
                         "elsewhere")


def _check_directory(option: str, name: str, seen: _Inputs) -> None:
    """A directory the command creates (or replaces with --force): its parent must exist (as
    for every other output: nothing creates parents), and no input may lie inside it."""
    if name == "" or "\0" in name:
        raise UsageError(f"{option}: give the directory to create")
    parent = os.path.dirname(name.rstrip("/")) or "."
    st = _stat(name)
    if st is not None and not stat.S_ISDIR(st.st_mode):
        raise UsageError(f"{option} {name}: exists and is not a directory")
    if not os.path.isdir(parent):
        if os.path.exists(parent):
            raise UsageError(f"{option} {name}: {parent} is not a directory")
        raise UsageError(f"{option} {name}: directory {parent} does not exist (create it first)")
    if st is None and not os.access(parent, os.W_OK | os.X_OK):
        raise UsageError(f"{option} {name}: cannot create a directory in {parent} (permission "
                         "denied or a read-only file system)")
    root = _real(name)
    for real, given in list(seen.reals.items()):
        if real == root or real.startswith(root.rstrip("/") + "/"):
            raise UsageError(f"{option} {name}: holds the input {given}; write into another "
                             "directory")
