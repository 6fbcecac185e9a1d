"""Fuzz cases that need kinfuse as a real process: signals at chosen moments, a stdout whose
reader stops reading or goes away, endless and huge inputs under a memory watch.

Measured per case (`check_process`): exit status (0/1/2, or the signal's 128+n when one was
sent; -n, killed by it after the command had ended, counts as the same), a traceback or a fatal
interpreter error on stderr, numpy warnings (PYTHONWARNINGS=error: a warning is a traceback),
a hang (no exit within the case's bound; with a signal, within SIGNAL_BOUND_S of the first
one), peak memory of the whole process tree (the sum of every process's resident set, polled
every POLL_S; at most MAX_TREE_MB), every input hashed before and after, files a failed run left
(any new name in the case's directory; a `.partial` whatever the exit), and descendants still
alive 2 s after the exit.
"""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from tests.fuzz.inputs import ROOT

POLL_S = 0.02
MAX_TREE_MB = 1024
SIGNAL_BOUND_S = 2.0  # the rule: every command ends within 2 s of a signal
PAGE = os.sysconf("SC_PAGE_SIZE")


@dataclass
class Spec:
    """What a process case runs: argv after `kinfuse`, the outputs it names, and how its
    stdin/stdout behave and which signals it gets when (seconds after kinfuse's first code
    ran: its signal handlers are in place)."""

    argv: list[str]
    outputs: list[Path] = field(default_factory=list)
    stdin: Path | None = None
    stdout: str = "devnull"  # devnull | stall (read nothing, never) | close:N (N bytes, then close)
    signals: list[tuple[float, int]] = field(default_factory=list)
    time_bound_s: float = 90.0
    expect: tuple[int, ...] = (0, 1, 2)


@dataclass
class ProcResult:
    argv: list[str]
    exit_code: int | None
    stderr: str
    seconds: float
    peak_mb: float
    after_signal_s: float | None
    left_alive: list[int]
    hang: bool


def children(pid: int) -> list[int]:
    """The pids of a process's children (Linux /proc), [] once it is gone."""
    try:
        return [int(x) for x in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def tree(pid: int) -> list[int]:
    """A process and all its descendants."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        todo += children(p)
    return out


def _rss_mb(pid: int) -> float:
    try:
        return int(Path(f"/proc/{pid}/statm").read_text().split()[1]) * PAGE / 2**20
    except (OSError, IndexError, ValueError):
        return 0.0


def _handles_sighup(pid: int) -> bool:
    """Whether kinfuse's own handlers are in place (Python itself never catches SIGHUP): before
    that, in the interpreter's start-up, no code of the project has run."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("SigCgt:"):
                return bool(int(line.split()[1], 16) >> (signal.SIGHUP - 1) & 1)
    except (OSError, ValueError):
        pass
    return False


def alive(pid: int) -> bool:
    """Running (not gone, not a zombie)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def run_process(spec: Spec, cwd: Path) -> ProcResult:
    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONWARNINGS="error::RuntimeWarning",
               COLUMNS="200")
    stdin = open(spec.stdin, "rb") if spec.stdin is not None else subprocess.DEVNULL
    r = w = None
    if spec.stdout == "devnull":
        stdout = subprocess.DEVNULL
    else:
        r, w = os.pipe()
        stdout = w
    t0 = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", "kinfuse", *spec.argv], cwd=cwd, stdin=stdin,
                            stdout=stdout, stderr=subprocess.PIPE, env=env,
                            start_new_session=True)
    if w is not None:
        os.close(w)
    if stdin is not subprocess.DEVNULL:
        stdin.close()
    os.set_blocking(proc.stderr.fileno(), False)
    err = bytearray()
    seen: set[int] = set()
    peak = 0.0
    pending = sorted(spec.signals)
    first_signal = ready = None
    to_read = int(spec.stdout.split(":")[1]) if spec.stdout.startswith("close:") else 0
    hang = False
    while True:
        code = proc.poll()
        now = time.monotonic() - t0
        if code is not None:
            break
        pids = tree(proc.pid)
        seen.update(pids[1:])
        peak = max(peak, sum(_rss_mb(p) for p in pids))
        if ready is None and pending and _handles_sighup(proc.pid):
            ready = now
        while pending and ready is not None and ready + pending[0][0] <= now:
            _, sig = pending.pop(0)
            first_signal = first_signal if first_signal is not None else time.monotonic()
            try:
                proc.send_signal(sig)
            except ProcessLookupError:
                pass
        if r is not None and spec.stdout.startswith("close:"):
            if to_read > 0:
                try:
                    os.set_blocking(r, False)
                    to_read -= len(os.read(r, to_read))
                except BlockingIOError:
                    pass
            if to_read <= 0:  # the reader goes away (`| head -c N`)
                os.close(r)
                r = None
        try:
            err += proc.stderr.read() or b""
        except (BlockingIOError, TypeError):
            pass
        bound = (first_signal - t0 + SIGNAL_BOUND_S) if first_signal is not None \
            else spec.time_bound_s
        if now > bound + 1.0:  # (1 s past the bound: the tree is killed, the case failed)
            hang = True
            break
        time.sleep(POLL_S)
    ended = time.monotonic()
    if hang:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        code = proc.wait()
    if r is not None:
        os.close(r)
    os.set_blocking(proc.stderr.fileno(), True)
    err += proc.stderr.read()
    proc.stderr.close()
    deadline = time.monotonic() + 2.0
    while any(alive(p) for p in seen) and time.monotonic() < deadline:
        time.sleep(POLL_S)
    left = [p for p in seen if alive(p)]
    for p in left:  # (the case fails; the run goes on clean)
        try:
            os.kill(p, signal.SIGKILL)
        except ProcessLookupError:
            pass
    return ProcResult(spec.argv, code, err.decode(errors="replace"), ended - t0, peak,
                      None if first_signal is None else ended - first_signal, left, hang)


def digest(paths) -> dict[str, str]:
    out = {}
    for p in paths:
        p = Path(p)
        try:
            if p.is_file():
                out[str(p)] = hashlib.sha1(p.read_bytes()).hexdigest()
        except OSError:
            continue
    return out


def inputs_of(argv: list[str], outputs: list[Path]) -> list[Path]:
    """Every regular file the argv names (and those in a named directory, one level down too),
    less the outputs."""
    skip = {str(o) for o in outputs}
    files = []
    for a in argv:
        p = Path(a)
        if a in skip or a.startswith("-") or len(a) > 4000:
            continue
        try:
            if p.is_file():
                files.append(p)
            elif p.is_dir():
                files += [q for q in p.iterdir() if q.is_file()]
                files += [q for d in p.iterdir() if d.is_dir() for q in d.iterdir() if q.is_file()]
        except OSError:
            continue
    return [f for f in files if str(f) not in skip and f.stat().st_size < 50_000_000]


def check_process(result: ProcResult, spec: Spec, before: dict, after: dict,
                  new_files: list[str]) -> list[str]:
    bad = []
    sigs = {s for _, s in spec.signals}
    allowed = set(spec.expect) | {128 + s for s in sigs} | {-s for s in sigs}
    if result.hang:
        bad.append(f"hang ({result.seconds:.1f} s; {result.after_signal_s} s after the signal)"
                   if spec.signals else f"hang ({result.seconds:.0f} s)")
    elif result.exit_code not in allowed:
        bad.append(f"exit {result.exit_code}")
    for marker in ("Traceback", "Fatal Python error", "Exception ignored"):
        if marker in result.stderr:
            at = result.stderr.index(marker)
            bad.append(f"{marker.lower()} on stderr: {result.stderr[at:at + 1500]!r} ... "
                       f"{result.stderr[-300:]!r}")
    if result.peak_mb > MAX_TREE_MB:
        bad.append(f"peak memory {result.peak_mb:.0f} MB (process tree)")
    if result.left_alive:
        bad.append(f"descendants alive 2 s after the exit: {result.left_alive}")
    changed = [p for p in before if before[p] != after.get(p)]
    if changed:
        bad.append(f"inputs changed: {changed}")
    partial = [n for n in new_files if n.endswith(".partial")]
    if partial:
        bad.append(f"partial files left: {partial}")
    if result.exit_code not in (0, None) and not sigs:
        if new_files:
            bad.append(f"failed run left {new_files}")
    return bad


def snapshot(d: Path) -> set[str]:
    return {str(p.relative_to(d)) for p in d.rglob("*")} if d.is_dir() else set()
