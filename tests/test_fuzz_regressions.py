"""Regression tests for issue 11 (hardening): outputs, signals, pipes, sessions, bad input.

Each test reproduces a found failure with real files and the real CLI, in process where the
behaviour allows it (CliRunner) and as a subprocess where it needs a real signal or pipe."""

from __future__ import annotations

import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from kinfuse.cli.app import app
from tests.fuzz.inputs import ROOT, body_stream_lines, make_session

runner = CliRunner()


def kinfuse(*args, input=None):
    return runner.invoke(app, [str(a) for a in args], input=input)


def one_line_error(result, code=2):
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    assert result.exit_code == code, result.output
    lines = [x for x in result.output.splitlines() if x.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), result.output
    return lines[0]


@pytest.fixture
def session(tmp_path):
    return make_session(tmp_path / "session")


def fuse_args(session, out):
    return ["-q", "fuse", session["s0"], session["s1"], "-e", session["extrinsics"], "-o", out]


# --- outputs ------------------------------------------------------------------------------------

def test_planted_partial_symlink_is_not_followed(session, tmp_path):
    victim = tmp_path / "victim"
    victim.write_text("keep")
    out = tmp_path / "out.jsonl"
    (tmp_path / "out.jsonl.partial").symlink_to(victim)
    assert kinfuse(*fuse_args(session, out)).exit_code == 0
    assert victim.read_text() == "keep"
    assert out.is_file() and not out.is_symlink()
    assert out.read_bytes().startswith(b'{"kinfuse":"fused"')


def test_special_targets_are_written_to_not_replaced(session, tmp_path):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    copy = tmp_path / "copy"
    with open(copy, "wb") as sink:
        reader = subprocess.Popen(["cat", str(fifo)], stdout=sink)
        assert kinfuse(*fuse_args(session, fifo)).exit_code == 0
        reader.wait(timeout=30)
    got = copy.read_bytes()
    assert got.startswith(b'{"kinfuse":"fused"') and got.count(b"\n") == 25
    assert fifo.is_fifo()
    assert kinfuse(*fuse_args(session, "/dev/null")).exit_code == 0
    assert Path("/dev/null").is_char_device()
    if os.geteuid() == 0:  # a device node of our own, as the issue's `mknod x c 1 3`
        node = tmp_path / "null"
        os.mknod(node, 0o666 | 0o020000, os.makedev(1, 3))
        assert kinfuse(*fuse_args(session, node)).exit_code == 0
        assert node.is_char_device()


@pytest.mark.parametrize("name", ["", "{d}/", "{d}", "{f}/x.jsonl", "{d}/missing/x.jsonl"])
def test_bad_output_names_are_one_line(session, tmp_path, name):
    out = name.format(d=tmp_path, f=session["s0"])
    line = one_line_error(kinfuse(*fuse_args(session, out)))
    assert "directory" in line or "empty" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["session"]


def test_full_disk_leaves_nothing(session, tmp_path):
    # /dev/full answers every write with ENOSPC: the direct-write path
    line = one_line_error(kinfuse(*fuse_args(session, "/dev/full")), code=1)
    assert "No space left on device" in line
    # a file size limit (EFBIG) is the same failure for the temporary-file path
    out = tmp_path / "big.jsonl"
    old_handler = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (20_000, hard))
    try:
        result = kinfuse(*fuse_args(session, out))
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, old_handler)
    line = one_line_error(result, code=1)
    assert str(out) in line and "nothing was kept" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["session"]


def _tmpfs(path: Path, size: str) -> bool:
    path.mkdir()
    if os.geteuid() != 0:
        return False
    return subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                          capture_output=True).returncode == 0


def test_real_full_disk(session, tmp_path):
    disk = tmp_path / "disk"
    if not _tmpfs(disk, "64k"):
        pytest.skip("needs root to mount a small tmpfs")
    try:
        for args in (fuse_args(session, disk / "f.jsonl"), fuse_args(session, disk / "f.mcap")):
            line = one_line_error(kinfuse(*args), code=1)
            assert "No space left on device" in line
            assert list(disk.iterdir()) == []
    finally:
        subprocess.run(["umount", str(disk)], check=True)


# --- signals and pipes --------------------------------------------------------------------------

def _cli(*args, **kw):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen([sys.executable, "-m", "kinfuse", *map(str, args)], env=env,
                            stderr=subprocess.PIPE, **kw)


def test_broken_pipe_is_a_normal_end(session):
    proc = _cli("fuse", session["s0"], session["s1"], "-e", session["extrinsics"],
                stdout=subprocess.PIPE)
    proc.stdout.readline()
    proc.stdout.close()  # `| head -1`
    err = proc.stderr.read()
    assert proc.wait(timeout=60) == 0, err
    assert b"Traceback" not in err


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signal_closes_the_mcap_validly(session, tmp_path, sig, code):
    from mcap.reader import make_reader

    lines = body_stream_lines("sensor0", n=200)
    fifo = tmp_path / "live.bodies.jsonl"
    os.mkfifo(fifo)
    out = tmp_path / "fused.mcap"
    proc = _cli("fuse", fifo, "-e", session["extrinsics"], "-o", out)
    with open(fifo, "wb") as w:  # a live writer: a frame every 10 ms
        for line in lines[:60]:
            w.write(line)
            w.flush()
            time.sleep(0.01)
        proc.send_signal(sig)
        time.sleep(0.3)
        err = proc.stderr.read1() if proc.poll() is None else b""
        for line in lines[60:70]:  # the writer goes on; fuse stops after the current frame
            try:
                w.write(line)
                w.flush()
            except BrokenPipeError:
                break
    assert proc.wait(timeout=60) == code
    err += proc.stderr.read()
    assert b"Traceback" not in err and b"SystemError" not in err, err
    assert err.decode().strip().splitlines()[-1].startswith("error: interrupted")
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()  # the footer and summary are there
        assert summary is not None and summary.statistics.message_count > 0
