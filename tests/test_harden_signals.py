"""Issue 26.2 and issue 21.5: SIGINT, SIGTERM and SIGHUP end every command within 2 s whatever
its output is doing, with exit 130 / 143 / 129, no traceback, no descendant left and no partial
file; an interrupt that a library turns into another error is still an interrupt; a missing
system library is one line. Real processes, real signals."""

from __future__ import annotations

import fcntl
import os
import signal
import subprocess
import sys
import termios
import time
from pathlib import Path

import orjson
import pytest

from tests.fuzz.inputs import ROOT, SAMPLE, make_session
from tests.fuzz.process import alive, tree

CODES = {signal.SIGINT: 130, signal.SIGTERM: 143, signal.SIGHUP: 129}
WAIT_S = 15  # far beyond the 2 s rule on a loaded machine; before the fix a stalled fuse never ended


def _env(**extra):
    return dict(os.environ, PYTHONPATH=os.pathsep.join([*extra.pop("path", []), str(ROOT)]),
                PYTHONWARNINGS="error::RuntimeWarning", **extra)


def _long_stream(src: Path, dst: Path, copies: int) -> Path:
    """`src` played `copies` times back to back (timestamps running on): input of a few MB,
    which a fuse reads and writes in processes of their own."""
    lines = src.read_bytes().splitlines(keepends=True)
    frames = [orjson.loads(x) for x in lines[1:] if x.strip()]
    span = frames[-1]["timestamp_usec"] - frames[0]["timestamp_usec"] + 33_333
    with open(dst, "wb") as f:
        f.write(lines[0])
        for k in range(copies):
            for n, rec in enumerate(frames):
                rec = dict(rec, timestamp_usec=rec["timestamp_usec"] + k * span,
                           frame_id=rec.get("frame_id", n) + k * len(frames))
                f.write(orjson.dumps(rec) + b"\n")
    return dst


@pytest.fixture(scope="module")
def big(tmp_path_factory):
    d = tmp_path_factory.mktemp("big")
    s = make_session(d / "s", frames=300)  # ~2 MB: read, fused and written in one process
    return {"s0": _long_stream(SAMPLE / "sensor0.bodies.jsonl", d / "sensor0.bodies.jsonl", 2),
            "s1": _long_stream(SAMPLE / "sensor1.bodies.jsonl", d / "sensor1.bodies.jsonl", 2),
            "extrinsics": s["extrinsics"], "small0": s["s0"], "small1": s["s1"]}


def _descendants(pid: int) -> set[int]:
    return set(tree(pid)) - {pid}


def _gone(pids, within_s: float = 2.0) -> set[int]:
    """The pids still alive `within_s` after now (polled: their end is the event awaited)."""
    deadline = time.monotonic() + within_s
    while True:
        left = {p for p in pids if alive(p)}
        if not left or time.monotonic() > deadline:
            return left
        time.sleep(0.02)


def _queued(fd: int) -> int:
    buf = bytearray(4)
    fcntl.ioctl(fd, termios.FIONREAD, buf)
    return int.from_bytes(buf, sys.byteorder)


def _blocked_writing(pid: int) -> bool:
    """Whether a process of the tree waits in the kernel to write a pipe (its wchan)."""
    for p in (pid, *_descendants(pid)):
        try:
            if Path(f"/proc/{p}/wchan").read_text().endswith("pipe_write"):
                return True
        except OSError:
            continue
    return False


def _wait_full(proc, fd: int) -> None:
    """Until the fuse has filled the pipe it writes and is blocked on it (the event awaited;
    a pipe holds 16 writes, whatever their size)."""
    deadline = time.monotonic() + 120
    while not (_queued(fd) and _blocked_writing(proc.pid)):
        assert proc.poll() is None, proc.stderr.read()
        assert time.monotonic() < deadline, "the fuse never blocked on its output"
        time.sleep(0.02)


@pytest.mark.parametrize("sigs", [[signal.SIGINT], [signal.SIGINT, signal.SIGINT],
                                  [signal.SIGTERM], [signal.SIGHUP]],
                         ids=["INT", "INT-INT", "TERM", "HUP"])
def test_a_consumer_that_stopped_reading_cannot_hold_fuse(big, tmp_path, sigs):
    streams = [big["s0"], big["s1"]]
    r, w = os.pipe()
    proc = subprocess.Popen([sys.executable, "-m", "kinfuse", "fuse", *map(str, streams),
                             "-e", str(big["extrinsics"]), "--lookahead", "0"], stdout=w,
                            stderr=subprocess.PIPE, env=_env(), start_new_session=True)
    os.close(w)
    try:
        _wait_full(proc, r)
        kids = _descendants(proc.pid)
        for s in sigs:
            proc.send_signal(s)
        code = proc.wait(timeout=WAIT_S)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        os.close(r)
    err = proc.stderr.read().decode()
    assert code == CODES[sigs[0]], err
    assert "Traceback" not in err, err
    assert not _gone(kids), "a child process outlived the fuse"


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP])
@pytest.mark.parametrize("suffix", [".jsonl", ".mcap"])
@pytest.mark.parametrize("delay", [0.5, 1.5, 3.0])
def test_a_signal_at_any_moment_leaves_no_partial_file(big, tmp_path, sig, suffix, delay):
    out = tmp_path / f"f{suffix}"
    proc = subprocess.Popen([sys.executable, "-m", "kinfuse", "fuse", str(big["s0"]),
                             str(big["s1"]), "-e", str(big["extrinsics"]), "-o", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=_env(),
                            start_new_session=True)
    time.sleep(delay)  # the moment is the test's parameter, not a wait for an event
    kids = _descendants(proc.pid)
    proc.send_signal(sig)
    try:
        code = proc.wait(timeout=WAIT_S)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    err = proc.stderr.read().decode()
    assert code in (CODES[sig], -sig, 0) and "Traceback" not in err, err
    assert not [p.name for p in tmp_path.iterdir() if p.name.endswith(".partial")]
    if out.exists():  # what is there is complete: the fused reader reads it to its end
        from kinfuse.io.fused import FusedReader

        with FusedReader(out) as reader:
            assert sum(1 for _ in reader) >= 0
    assert not _gone(kids)


def _fake_open3d(tmp_path: Path, body: str) -> Path:
    pkg = tmp_path / "fake" / "open3d"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text(body)
    return tmp_path / "fake"


def test_an_interrupt_that_an_import_turns_into_an_import_error(tmp_path):
    """open3d's initialisation, interrupted by Ctrl-C, raised `ImportError: initialization
    failed` (pybind11 turns the KeyboardInterrupt into it): still `interrupted`, exit 130."""
    fake = _fake_open3d(tmp_path, "import os, signal\ntry:\n    os.kill(os.getpid(), "
                                  "signal.SIGINT)\n    signal.pause()\nexcept KeyboardInterrupt:"
                                  "\n    raise ImportError('initialization failed')\n")
    r = subprocess.run([sys.executable, "-m", "kinfuse", "calibrate", str(SAMPLE), "-o",
                        str(tmp_path / "e.json")], capture_output=True, timeout=300,
                       env=_env(path=[str(fake)]))
    err = r.stderr.decode()
    assert r.returncode == 130 and "Traceback" not in err, err
    assert err.strip().splitlines()[-1] == "error: interrupted (SIGINT)"
    assert not (tmp_path / "e.json").exists()


def test_a_missing_libusb_says_what_to_install(tmp_path):
    fake = _fake_open3d(tmp_path, "raise ImportError('libusb-1.0.so.0: cannot open shared "
                                  "object file: No such file or directory')\n")
    r = subprocess.run([sys.executable, "-m", "kinfuse", "calibrate", str(SAMPLE), "-o",
                        str(tmp_path / "e.json")], capture_output=True, timeout=300,
                       env=_env(path=[str(fake)]))
    err = r.stderr.decode().strip().splitlines()
    assert r.returncode == 1 and len(err) == 1, err
    assert "apt-get install libusb-1.0-0" in err[0]


def test_an_interrupt_swallowed_by_a_callback_is_raised_again():
    """A signal whose Interrupted is raised inside a weakref callback (the import machinery's
    module locks have them) is printed as "Exception ignored" and lost by Python: the fuzz run
    found one. It must come out again, from where it can propagate, and print nothing."""
    code = (
        "import os, signal, time, weakref\n"
        "from kinfuse.cli import signals\n"
        "signals.install()\n"
        "class A: pass\n"
        "a = A()\n"
        "r = weakref.ref(a, lambda ref: os.kill(os.getpid(), signal.SIGINT))\n"
        "try:\n"
        "    del a\n"
        "    t = time.monotonic()\n"
        "    while time.monotonic() - t < 0.8: pass\n"
        "    print('lost')\n"
        "except KeyboardInterrupt:\n"
        "    print('raised')\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                       env=_env())
    assert r.stdout.strip() == "raised", (r.stdout, r.stderr)
    assert "Exception ignored" not in r.stderr and "Traceback" not in r.stderr, r.stderr
