"""The one way kinfuse writes an output file: exclusively created temporary file, fsync, rename.

- A regular target (or a name that does not exist yet) is written to a temporary file created
  exclusively (O_EXCL) in the target's directory, flushed and fsynced, then renamed over the
  target. A name planted beside it (a symlink at `<out>.partial`) is never followed or reused.
- A target that exists and is not a regular file (a device such as /dev/null, a FIFO,
  /dev/stdout) is written straight to: renaming over it would replace the device with a file.
- "-" is stdout.
- A symlink is followed: the file it names is the one replaced (the link stays). A name that
  stands for a descriptor (/dev/stdout, /dev/stdin, /dev/fd/N, /proc/self/fd/N) is written
  straight to, whatever it points at: renaming over it would replace the system's link (a
  stdout redirected to a file made `-o /dev/stdout` replace /dev/stdout itself).
- A directory, an empty name, a name ending in "/", a parent that is not a directory or does not
  exist: a UsageError in one line, before anything is written.
- Any OSError while writing (ENOSPC, EFBIG, EIO, a closed pipe) is an OutputError in one line
  naming the file, and the temporary file is removed: a failed run leaves nothing under the final
  name. `keep_partial=True` (recording, where every frame matters) instead writes `<out>.partial`
  (created exclusively after removing a stale one, never followed) and keeps it on failure.
"""

from __future__ import annotations

import errno
import os
import stat
import sys
import tempfile

from kinfuse.errors import OutputError, UsageError

PARTIAL = ".partial"
# Temporary files being written (not the keep_partial ones, which hold a recording's frames):
# what a process that must end at once (kinfuse.cli.signals.hard_exit) removes first.
_LIVE: set[str] = set()


def abandon_all() -> None:
    """Remove every temporary output this process is writing (its last act before os._exit)."""
    for path in list(_LIVE):
        try:
            os.unlink(path)
        except OSError:
            pass
        _LIVE.discard(path)


_DESCRIPTOR_DIRS = ("/dev", "/dev/fd", "/proc/self/fd")


def final_name(path: str) -> str:
    """The name a finished output is renamed to: a symlink's target (see the module doc)."""
    if not os.path.islink(path):
        return path
    return os.path.realpath(path)


def _descriptor(path: str) -> bool:
    """/dev/stdout, /dev/fd/1, /proc/self/fd/1 and the like: a link to a process's descriptor."""
    if not os.path.islink(path):
        return False
    where = os.path.dirname(os.path.abspath(path))
    return where in _DESCRIPTOR_DIRS or os.path.realpath(where).startswith("/proc/")


def check_target(path: str) -> tuple[str, bool]:
    """(directory the temporary file goes in, whether `path` is written straight to) for an
    output name, or a UsageError saying why it cannot be one."""
    if path == "":
        raise UsageError("output name is empty: give a file name (or - for stdout)")
    if "\0" in path:
        raise UsageError(f"output name {path!r} holds a NUL byte")
    if path.endswith(("/", os.sep)):
        raise UsageError(f"{path}: names a directory; give a file name")
    try:
        st = os.stat(path)
    except FileNotFoundError:
        st = None
    except NotADirectoryError:
        raise UsageError(f"{path}: a parent of it is not a directory") from None
    except OSError as e:
        raise UsageError(f"{path}: cannot use as output ({e.strerror})") from None
    if st is not None and stat.S_ISDIR(st.st_mode):
        raise UsageError(f"{path}: is a directory; give a file name")
    if st is not None and not stat.S_ISREG(st.st_mode) or _descriptor(path):
        return os.path.dirname(path) or ".", True
    parent = os.path.dirname(final_name(path)) or "."
    if not os.path.isdir(parent):
        if os.path.exists(parent):
            raise UsageError(f"{path}: {parent} is not a directory")
        raise UsageError(f"{path}: directory {parent} does not exist (create it first)")
    return parent, False


def _umask_mode() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def _reason(e: OSError) -> str:
    return e.strerror or type(e).__name__


class _Guarded:
    """The open file, with every OSError turned into one OutputError line naming the output.

    Only write/flush/tell/seek: what orjson lines, the mcap Writer and matplotlib use. tell()
    on a pipe, a FIFO or a terminal (no position to ask) is the bytes written so far: the mcap
    Writer only asks it for the offsets its index records, and never seeks."""

    def __init__(self, output: Output, raw):
        self._output = output
        self._raw = raw
        self._written = 0
        try:
            self._seekable = raw.seekable()
        except (OSError, ValueError):
            self._seekable = False

    def write(self, data):
        try:
            n = self._raw.write(data)
        except OSError as e:
            self._output._failed(e)
        self._written += len(data) if n is None else n
        return n

    def flush(self):
        try:
            self._raw.flush()
        except OSError as e:
            self._output._failed(e)

    def tell(self):
        return self._raw.tell() if self._seekable else self._written

    def seek(self, *args):
        return self._raw.seek(*args)

    def seekable(self):
        return self._raw.seekable()

    def writable(self):
        return True

    @property
    def closed(self):
        return self._raw.closed


class Output:
    """A context manager writing one output file (see the module docstring); `file` takes bytes.

    `commit()` makes it final, `abandon()` drops it (or keeps `<out>.partial` with
    keep_partial). Leaving the `with` block commits, or abandons on an exception."""

    def __init__(self, path, keep_partial: bool = False):
        self.path = os.fspath(path)
        self.keep_partial = keep_partial
        self.tmp_path: str | None = None
        self.stdout = self.path == "-"
        self.done = False
        self.failed: str | None = None  # why a write failed; commit() then refuses
        if self.stdout:
            self.direct = True
            raw = sys.stdout.buffer
        else:
            parent, self.direct = check_target(self.path)
            try:
                raw = open(self.path, "wb") if self.direct else self._open_temporary(parent)
            except OSError as e:
                raise OutputError(f"{self.path}: cannot create ({_reason(e)})") from None
        self._raw = raw
        self.file = _Guarded(self, raw)

    def _open_temporary(self, parent: str):
        flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) \
            | getattr(os, "O_CLOEXEC", 0)
        if self.keep_partial:
            self.tmp_path = self.path + PARTIAL
            try:  # a stale one (or anything planted there) goes; unlink does not follow links
                os.unlink(self.tmp_path)
            except FileNotFoundError:
                pass
            fd = os.open(self.tmp_path, flags, _umask_mode())
        else:
            base = os.path.basename(final_name(self.path))
            fd, self.tmp_path = tempfile.mkstemp(prefix=f".{base}.", suffix=PARTIAL, dir=parent)
            _LIVE.add(self.tmp_path)
            os.fchmod(fd, _umask_mode())  # mkstemp makes it 0600; outputs are for everyone
        # a large buffer: a fused crowd's frame is about 10 kB, past the default 8 kB, and a
        # write call per frame cost a few % of a fuse
        return os.fdopen(fd, "wb", buffering=1 << 20)

    def __enter__(self):
        return self.file

    def _failed(self, e: OSError):
        """A write failed: drop the temporary file, say what happened in one line."""
        self._drop()
        self.failed = _reason(e)
        if self.stdout and e.errno == errno.EPIPE:
            raise e  # the reader went away: the CLI ends normally
        kept = f"; kept what was written in {self.tmp_path}" if self.keep_partial and \
            self.tmp_path else ("" if self.direct else "; nothing was kept")
        raise OutputError(f"{self.path}: cannot write ({_reason(e)}){kept}") from None

    def _drop(self):
        if self.done:
            return
        self.done = True
        if self.stdout:
            return
        try:
            self._raw.close()
        except OSError:
            pass
        if self.tmp_path is not None and not self.keep_partial:
            try:
                os.unlink(self.tmp_path)
            except FileNotFoundError:
                pass
            _LIVE.discard(self.tmp_path)

    def commit(self) -> None:
        if self.failed:
            where = f"; what was written is in {self.tmp_path}" if self.keep_partial else ""
            raise OutputError(f"{self.path}: not finished, a write failed ({self.failed}){where}")
        if self.done:
            return
        if self.stdout:
            self.file.flush()
            self.done = True
            return
        try:
            self._raw.flush()
            if not self.direct:
                os.fsync(self._raw.fileno())
            self._raw.close()
            if self.tmp_path is not None:
                os.replace(self.tmp_path,
                           self.path if self.keep_partial else final_name(self.path))
                _LIVE.discard(self.tmp_path)
        except OSError as e:
            self._failed(e)
        self.done = True
        self._sync_dir()

    def _sync_dir(self):
        if self.direct:
            return
        try:
            fd = os.open(os.path.dirname(final_name(self.path)) or ".", os.O_RDONLY)
        except OSError:
            return
        try:
            os.fsync(fd)
        except OSError:  # some file systems cannot sync a directory; the data is synced
            pass
        finally:
            os.close(fd)

    def disown(self) -> None:
        """Another process (the fuse's writing child) finished this output: forget it here,
        without touching the file."""
        self.done = True
        _LIVE.discard(self.tmp_path)

    def abandon(self) -> None:
        if self.done:
            return
        if self.keep_partial:
            try:
                self._raw.flush()
            except OSError:
                pass
        self._drop()

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.commit()
        else:
            self.abandon()
