"""Regression tests for issue 11 (hardening): outputs, signals, pipes, sessions, bad input.

Each test reproduces a found failure with real files and the real CLI, in process where the
behaviour allows it (CliRunner) and as a subprocess where it needs a real signal or pipe."""

from __future__ import annotations

import os
import re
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
    lines = [x for x in result.stderr.splitlines() if x.strip()]
    errors = [x for x in lines if x.startswith("error:")]
    assert len(errors) == 1 and all(x.startswith(("error:", "warning:")) for x in lines), \
        result.stderr
    return errors[0]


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


# --- sessions -----------------------------------------------------------------------------------

FUZZ = ROOT / "tests" / "data" / "fuzz"


@pytest.mark.parametrize("name", sorted(p.name for p in FUZZ.glob("session_*.json")))
def test_session_json_of_the_wrong_shape(session, tmp_path, name):
    d = session["session"].parent
    fused = tmp_path / "f.jsonl"
    assert kinfuse(*fuse_args(session, fused)).exit_code == 0
    (d / "session.json").write_bytes((FUZZ / name).read_bytes())
    for args in (["inspect", d, "--plot", tmp_path / "p.png"],
                 ["calibrate", d, "-o", tmp_path / "e.json", "--method", "skeleton"],
                 ["inspect", fused, "--truth", d]):
        line = one_line_error(kinfuse(*args))
        assert "session.json" in line
    assert not (tmp_path / "e.json").exists() and not (tmp_path / "p.png").exists()


def test_readme_plot_of_a_session_directory(session, tmp_path):
    out = tmp_path / "top.png"
    result = kinfuse("inspect", session["session"].parent, "--plot", out)
    assert result.exit_code == 0, result.output
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# --- kinfuse reads its own outputs --------------------------------------------------------------

@pytest.fixture
def fused(session, tmp_path):
    paths = {}
    for ext in ("jsonl", "mcap"):
        out = tmp_path / f"fused.{ext}"
        assert kinfuse(*fuse_args(session, out)).exit_code == 0
        paths[ext] = out
    return paths


def test_inspect_reads_a_fused_mcap_and_scores_it(session, fused):
    import json

    result = kinfuse("inspect", fused["mcap"], "--json", "--truth", session["session"].parent)
    assert result.exit_code == 0, result.output
    rows = [json.loads(x) for x in result.output.splitlines() if x.startswith("{")]
    assert rows[0]["kind"] == "fused" and rows[0]["frames"] == 24
    assert rows[1]["kind"] == "score"
    jsonl = json.loads(kinfuse("inspect", fused["jsonl"], "--json").output.splitlines()[0])
    assert {k: jsonl[k] for k in ("frames", "people", "person_frames")} == \
        {k: rows[0][k] for k in ("frames", "people", "person_frames")}


def _edit_fused(path, header=None, frame=None):
    import json

    lines = path.read_bytes().splitlines()
    if header is not None:
        lines[0] = header(lines[0])
    if frame is not None:
        rec = json.loads(lines[3])
        frame(rec)
        lines[3] = json.dumps(rec).encode()
    path.write_bytes(b"\n".join(lines) + b"\n")


@pytest.mark.parametrize("case, expect", [
    (dict(frame=lambda r: r.pop("timestamp_usec")), "line 4"),
    (dict(frame=lambda r: r.update(bodies=1)), "line 4"),
    (dict(frame=lambda r: r.update(timestamp_usec=True)), "timestamp_usec"),
    (dict(frame=lambda r: r["bodies"][0].update(joint_positions=[[1, 2]] * 32)), "32x3"),
    (dict(frame=lambda r: r["bodies"][0]["joint_positions"][0].__setitem__(0, "12")), "string"),
    (dict(header=lambda h: h[: len(h) // 2]), "line 1"),
    (dict(header=lambda h: h.replace(b'"fused"', b'"bodies"', 1)), "line"),
])
def test_bad_fused_jsonl_is_one_line(session, fused, tmp_path, case, expect):
    _edit_fused(fused["jsonl"], **case)
    for args in (["inspect", fused["jsonl"]], ["inspect", fused["jsonl"], "--truth",
                                               session["session"].parent],
                 ["inspect", fused["jsonl"], "--plot", tmp_path / "p.png"]):
        line = one_line_error(kinfuse(*args))
        assert expect in line
    assert not (tmp_path / "p.png").exists()


def test_body_stream_whose_header_says_fused(session, tmp_path):
    lines = session["s0"].read_bytes().split(b"\n", 1)
    session["s0"].write_bytes(lines[0].replace(b'"bodies"', b'"fused"', 1) + b"\n" + lines[1])
    one_line_error(kinfuse("inspect", session["s0"]))
    one_line_error(kinfuse(*fuse_args(session, tmp_path / "f.jsonl")))


# --- odd numbers and options ----------------------------------------------------------------------

@pytest.mark.parametrize("option", [["--max-gap", "nan"], ["--max-gap", "inf"],
                                    ["--weights", "nan,0.25,0.5,1"], ["--rate", "inf"],
                                    ["--time-offset", "sensor0=" + "9" * 30],
                                    ["--max-jump", "nan"]])
def test_odd_fuse_options_are_one_line(session, tmp_path, option):
    out = tmp_path / "f.jsonl"
    one_line_error(kinfuse(*fuse_args(session, out), *option))
    assert not out.exists()


def test_fused_mcap_with_times_outside_its_range(session, tmp_path):
    for offset in (str(-10**16), str(-10**16 + 1)):  # before 1970 even with the session's clock
        out = tmp_path / "f.mcap"
        args = ["fuse", session["s0"], "-e", session["extrinsics"], "-o", out,
                "--time-offset", f"sensor0={offset}"]
        line = one_line_error(kinfuse(*args))
        assert "MCAP" in line or "time-offset" in line
        assert list(tmp_path.iterdir()) == [session["session"].parent]


def test_one_wild_timestamp_does_not_make_an_endless_output(session, tmp_path):
    lines = session["s0"].read_bytes().splitlines(keepends=True)
    lines[10] = lines[10].replace(b'"timestamp_usec":', b'"timestamp_usec":1000000000000000,'
                                  b'"x":', 1)
    session["s0"].write_bytes(b"".join(lines))
    out = tmp_path / "f.jsonl"
    result = kinfuse("fuse", session["s0"], session["s1"], "-e", session["extrinsics"], "-o", out)
    assert result.exit_code == 0, result.output
    assert "dropped 1 frames more than 60 s after" in result.output
    assert out.read_bytes().count(b"\n") <= 26


def test_a_sensor_far_off_in_time_is_skipped_not_filled(session, tmp_path):
    out = tmp_path / "f.jsonl"
    result = kinfuse("fuse", session["s0"], session["s1"], "-e", session["extrinsics"], "-o", out,
                     "--time-offset", "sensor1=100000000000")
    assert result.exit_code == 0, result.output
    assert "skips 1 stretches" in result.output
    assert out.read_bytes().count(b"\n") <= 60


@pytest.mark.parametrize("name", ["manual_30_digit_yaw.yaml", "manual_translation_1e308.yaml",
                                  "manual_bad_yaml.yaml"])
def test_manual_poses_with_odd_numbers(tmp_path, name):
    out = tmp_path / "e.json"
    one_line_error(kinfuse("calibrate", FUZZ / name, "-o", out, "--method", "manual"))
    assert not out.exists()


def test_extrinsics_with_a_huge_translation(session, tmp_path):
    import json

    doc = json.loads(session["extrinsics"].read_text())
    first = next(iter(doc["sensors"].values()))
    first["sensor_to_world"][0][3] = 1e308
    session["extrinsics"].write_text(json.dumps(doc))
    line = one_line_error(kinfuse(*fuse_args(session, tmp_path / "f.jsonl")))
    assert "translation" in line


def test_rich_markup_in_paths_and_sensor_ids(session, tmp_path):
    odd = tmp_path / "[red]odd["
    odd.mkdir()
    text = session["s0"].read_bytes().replace(b'"sensor":"sensor0"', b'"sensor":"[/x]"', 1)
    stream = odd / "x].bodies.jsonl"  # the path holds [/x]
    stream.write_bytes(text)
    for args in (["inspect", stream], ["inspect", odd / "missing[/x].jsonl"],
                 ["fuse", stream, "-e", session["extrinsics"], "-o", odd / "f.jsonl"],
                 ["calibrate", stream, session["s1"], "-o", odd / "e.json"]):
        result = kinfuse(*args)
        assert result.exception is None or isinstance(result.exception, SystemExit), \
            result.exception
        assert result.exit_code in (0, 2)


def test_damaged_mkv_headers_are_one_line(tmp_path):
    import random

    from tests.fuzz.harness import flip_head

    src = (ROOT / "tests" / "data" / "recording.mkv").read_bytes()
    # seeds that flipped bytes inside Info, Tracks, Tags or Attachments (found by the fuzz run)
    for seed in range(40):
        bad = tmp_path / "bad.mkv"
        bad.write_bytes(flip_head(random.Random(seed), src))
        result = kinfuse("inspect", bad)
        assert result.exception is None or isinstance(result.exception, SystemExit), \
            (seed, result.exception)
        assert result.exit_code in (0, 2), (seed, result.output)


def test_record_on_a_full_disk_says_failed(tmp_path):
    import json

    disk = tmp_path / "disk"
    if not _tmpfs(disk, "400k"):
        pytest.skip("needs root to mount a small tmpfs")
    try:
        out = disk / "s"
        result = kinfuse("record", "--device", "sim", "--scene", "paper", "--seconds", "20",
                         "--no-depth", "--out", out)
        line = one_line_error(result, code=1)
        assert "disk full" in line or "No space left" in line
        doc = json.loads((out / "session.json").read_text())
        assert doc["status"] == "failed" and "disk full" in doc["error"]
        assert any(n.startswith("kept: ") for n in doc["notes"])
        names = {p.name for p in out.iterdir()}
        # the stream that hit the full disk stays .partial; nothing incomplete looks finished
        assert any(n.endswith(".bodies.jsonl.partial") for n in names), names
        for n in names:
            if n.endswith(".bodies.jsonl"):
                assert n + ".partial" not in names
        assert ".session.reserve" not in names
    finally:
        subprocess.run(["umount", str(disk)], check=True)


# --- strict body readers (after "io: readers decided") ------------------------------------------

def _stream_with(session, edit):
    lines = session["s0"].read_bytes().splitlines(keepends=True)
    lines[5] = edit(lines[5])
    session["s0"].write_bytes(b"".join(lines))


@pytest.mark.parametrize("edit, expect", [
    (lambda x: x.replace(b'"timestamp_usec":', b'"timestamp_usec":true,"t":', 1), "integers"),
    (lambda x: x.replace(b'"timestamp_usec":', b'"timestamp_usec":100000000000000000,"t":', 1),
     "out of range"),
    (lambda x: re.sub(rb'"joint_positions":\[\[[^,]+', b'"joint_positions":[["12"', x, count=1),
     "string"),
    (lambda x: re.sub(rb'"joint_positions":\[\[[^,]+', b'"joint_positions":[[true', x, count=1),
     "boolean"),
    (lambda x: x.replace(b'"body_id":', b'"body_id":[[1,2]],"b":', 1), "body_id"),
    # ragged: one joint with 4 values next to one with 2 (the same count of numbers), in the
    # positions and in the orientations; both the simdjson fast path (kinfuse.io.body_lines)
    # and the general path refuse it
    (None, "32x3"),
    (None, "32x4"),
])
def test_strict_body_readers(session, tmp_path, edit, expect):
    if edit is None:
        key = b'"joint_positions":[[' if expect == "32x3" else b'"joint_orientations":[['

        def edit(x):  # noqa: F811 - [a,b,c],[d,e,f] -> [a,b,c,99999],[d,e]
            head, rest = x.split(key, 1)
            first, rest = rest.split(b"],[", 1)
            second, rest = rest.split(b"]", 1)
            second = b",".join(second.split(b",")[:-1])
            return head + key + first + b",0.5],[" + second + b"]" + rest
    _stream_with(session, edit)
    for args in (["inspect", session["s0"]], fuse_args(session, tmp_path / "f.jsonl")):
        line = one_line_error(kinfuse(*args))
        assert "line 6" in line and expect in line, line
    assert not (tmp_path / "f.jsonl").exists()


# --- the same bad input, the same exit in every command --------------------------------------------

def test_a_duplicate_sensor_is_bad_input_in_calibrate_and_fuse(session, tmp_path):
    copy = tmp_path / "copy.bodies.jsonl"
    copy.write_bytes(session["s0"].read_bytes())
    for args in (["calibrate", session["s0"], copy, "-o", tmp_path / "e.json"],
                 ["calibrate", session["s0"], session["s0"], "-o", tmp_path / "e.json"],
                 ["fuse", session["s0"], copy, "-e", session["extrinsics"], "-o",
                  tmp_path / "f.jsonl"]):
        line = one_line_error(kinfuse(*args))
        assert "sensor0" in line and "given twice" in line, line
    assert not (tmp_path / "e.json").exists() and not (tmp_path / "f.jsonl").exists()


def test_record_refuses_a_negative_seed(tmp_path):
    # found by the fuzz run (record_args:253): numpy's "expected non-negative integer" traceback
    one_line_error(kinfuse("record", "--device", "sim", "--scene", "paper", "--seconds", "0.2",
                           "--no-depth", "--out", tmp_path / "rec", "--seed", "-1"))
    assert not (tmp_path / "rec").exists()


# --- --follow, FIFOs, unbounded lines ----------------------------------------------------------

def _write_slowly(path, chunks, pause_s):
    """A writer thread: each chunk appended and flushed, `pause_s` (a float or a list) between."""
    import threading

    pauses = pause_s if isinstance(pause_s, list) else [pause_s] * len(chunks)

    def run():
        with open(path, "ab") as f:
            for chunk, pause in zip(chunks, pauses, strict=True):
                time.sleep(pause)
                f.write(chunk)
                f.flush()

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


def test_follow_waits_through_a_pause_and_a_half_written_header(session, tmp_path):
    lines = session["s0"].read_bytes().splitlines(keepends=True)
    live = tmp_path / "live.bodies.jsonl"
    live.write_bytes(lines[0][:25])  # the header is half written when fuse starts
    rest = [lines[0][25:]] + lines[1:13] + [b"".join(lines[13:])]
    pauses = [0.4] + [0.01] * 12 + [2.6]  # then the writer pauses longer than the old 2 s
    writer = _write_slowly(live, rest, pauses)
    out = tmp_path / "f.jsonl"
    result = kinfuse("fuse", live, "-e", session["extrinsics"], "-o", out, "--follow",
                     "--follow-timeout", "4")
    writer.join()
    assert result.exit_code == 0, result.output
    assert out.read_bytes().count(b"\n") == len(lines)  # the header and every frame
    warnings = [x for x in result.stderr.splitlines() if x.startswith("warning:")]
    assert len(warnings) == 1 and "no new data for 4 s (--follow-timeout)" in warnings[0]
    assert f"after {len(lines) - 1} frames" in warnings[0]


def test_follow_reads_a_recording_partial_and_ends_with_the_session(session, tmp_path):
    """`kinfuse record` writes NAME.partial and renames it when the session ends: following
    NAME before it exists reads the .partial, and ends at the rename, not after the timeout."""
    lines = session["s0"].read_bytes().splitlines(keepends=True)
    final = tmp_path / "sensor0.bodies.jsonl"
    partial = tmp_path / "sensor0.bodies.jsonl.partial"
    import threading

    def recorder():
        time.sleep(0.5)  # fuse starts before the recording does
        with open(partial, "wb") as f:
            for line in lines:
                f.write(line)
                f.flush()
                time.sleep(0.01)
        time.sleep(0.3)
        os.rename(partial, final)

    t = threading.Thread(target=recorder, daemon=True)
    t.start()
    out = tmp_path / "f.jsonl"
    result = kinfuse("fuse", final, "-e", session["extrinsics"], "-o", out, "--follow",
                     "--follow-timeout", "30")
    t.join()
    assert result.exit_code == 0, result.output
    assert out.read_bytes().count(b"\n") == len(lines)
    # the rename ended it, not the 30 s timeout (which would say "no new data for 30 s")
    assert "warning" not in result.stderr


def test_follow_gives_up_on_a_file_that_never_appears(session, tmp_path):
    line = one_line_error(kinfuse("fuse", tmp_path / "never.bodies.jsonl", "-e",
                                  session["extrinsics"], "-o", tmp_path / "f.jsonl", "--follow",
                                  "--follow-timeout", "0.5"))
    assert "never.bodies.jsonl" in line and "never.bodies.jsonl.partial" in line
    assert "waited 0.5 s" in line  # it gave up at the timeout given
    assert not (tmp_path / "f.jsonl").exists()


@pytest.mark.parametrize("value", ["nan", "0", "-1"])
def test_follow_timeout_must_be_positive(session, tmp_path, value):
    one_line_error(kinfuse(*fuse_args(session, tmp_path / "f.jsonl"), "--follow",
                           "--follow-timeout", value))


@pytest.mark.parametrize("follow", [[], ["--follow"]])
def test_a_fifo_without_a_writer_does_not_block(session, tmp_path, follow):
    fifo = tmp_path / "live.bodies.jsonl"
    os.mkfifo(fifo)
    # a blocking open would never return (no writer comes): returning is the behaviour
    line = one_line_error(kinfuse("fuse", fifo, "-e", session["extrinsics"], "-o",
                                  tmp_path / "f.jsonl", "--follow-timeout", "0.5", *follow))
    assert "FIFO" in line and "0.5 s" in line
    assert not (tmp_path / "f.jsonl").exists()


def _holds_open(pid: int, path: Path) -> bool:
    """Whether process `pid` has `path` open (Linux /proc)."""
    fds = Path(f"/proc/{pid}/fd")
    try:
        return any(os.path.realpath(fd) == str(path.resolve()) for fd in fds.iterdir())
    except OSError:  # the process is gone or an fd closed while listing
        return False


def test_a_signal_ends_a_wait_for_a_fifo_writer(session, tmp_path):
    fifo = tmp_path / "live.bodies.jsonl"
    os.mkfifo(fifo)
    proc = _cli("fuse", fifo, "-e", session["extrinsics"], "-o", tmp_path / "f.jsonl",
                "--follow-timeout", "inf")
    try:
        # Signal only once the fuser holds the FIFO open (its handlers are installed before it
        # opens inputs): a fixed sleep raced the start-up on a loaded machine (-15, not 143).
        deadline = time.monotonic() + 60
        while not _holds_open(proc.pid, fifo):
            assert proc.poll() is None and time.monotonic() < deadline, "never opened the FIFO"
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 143
        err = proc.stderr.read().decode()
        assert "Traceback" not in err and err.strip().splitlines()[-1].startswith(
            "error: interrupted (SIGTERM)"), err
    finally:
        proc.kill()
        proc.wait()


def test_an_endless_line_on_stdin_is_refused(session, tmp_path):
    """`fuse - < /dev/zero` grew until MemoryError: a line has a length bound."""
    header = session["s0"].read_bytes().split(b"\n", 1)[0] + b"\n"
    out = tmp_path / "f.jsonl"
    for data in (b"\0" * (3 << 20), header + b"\0" * (3 << 20),
                 header + b'{"timestamp_usec":1,"bodies":[' + b"1," * (2 << 20) + b"1]}\n"):
        line = one_line_error(kinfuse("fuse", "-", "-e", session["extrinsics"], "-o", out,
                                      input=data))
        assert "longer than 1048576 bytes" in line and ("line 1" in line or "line 2" in line)
        assert not out.exists()


def test_deep_nesting_on_stdin_is_one_line(session, tmp_path):
    header = session["s0"].read_bytes().split(b"\n", 1)[0] + b"\n"
    for data in (header + b"[" * 100_000 + b"]" * 100_000 + b"\n",
                 header + b'{"timestamp_usec":1,"bodies":' + b"[" * 5000 + b"\n"):
        one_line_error(kinfuse("fuse", "-", "-e", session["extrinsics"], "-o",
                               tmp_path / "f.jsonl", input=data))


# --- inputs the long fuzz run found bugs with (tests/data/fuzz/<target>_<seed>.*) ---------------

def _found_cases():
    return sorted(p.name for p in FUZZ.iterdir()
                  if re.match(r"(ntu|extrinsics|bodies_jsonl|k4abt_json|fused_jsonl|fused_mcap|"
                               r"truth)_\d+\.",
                              p.name))


@pytest.mark.parametrize("name", _found_cases())
def test_inputs_the_fuzz_run_found_bugs_with(session, tmp_path, name):
    """Each through every command that reads its kind: no traceback, no numpy RuntimeWarning
    (an overflow reaching stderr), exit 0 or 2, nothing left by a failed run."""
    from tests.fuzz.harness import check, run

    kind = name.rsplit("_", 1)[0]
    bad = tmp_path / ("sensor0" + "".join(Path(name).suffixes) if kind != "extrinsics"
                      else name)
    bad.write_bytes((FUZZ / name).read_bytes())
    out = tmp_path / "f.jsonl"
    if kind == "extrinsics":
        runs = [["inspect", bad], ["fuse", session["s0"], session["s1"], "-e", bad, "-o", out]]
    elif kind == "fused_mcap":
        runs = [["inspect", bad], ["inspect", bad, "--truth", session["session"].parent]]
    else:
        runs = [["inspect", bad], ["fuse", bad, "-e", session["extrinsics"], "-o", out]]
    for argv in runs:
        result = run([str(a) for a in argv], time_bound_s=120)
        assert not check(result, [out]), (argv, check(result, [out]), result.output)
        assert result.exit_code in (0, 2)
        out.unlink(missing_ok=True)


def test_record_refuses_an_empty_out(tmp_path, monkeypatch):
    # found by the fuzz run: `--out ''` is Path('.'), and with --force it recorded into the
    # working directory (the repository, there)
    monkeypatch.chdir(tmp_path)
    for extra in ([], ["--force"]):
        one_line_error(kinfuse("record", "--device", "sim", "--scene", "paper", "--seconds",
                               "0.2", "--no-depth", "--out", "", *extra))
    assert list(tmp_path.iterdir()) == []


# --- Found items that had no test of their own ---------------------------------------------------

def _capture(tmp_path, session, flip_channel: bool = False, topics=("bodies",)):
    """A real capture MCAP of the session's first stream (the mcap library's writer), with its
    messages' channel id pointing at no channel when flip_channel."""
    from mcap.writer import Writer

    path = tmp_path / "capture.mcap"
    lines = session["s0"].read_bytes().splitlines()
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        schema = w.register_schema("kinfuse.BodyFrame", "jsonschema", b"{}")
        for topic in topics:
            channel = w.register_channel(f"/sensor0/{topic}", "json", schema,
                                         {"joint_set": "k4abt32"})
            for k, line in enumerate(lines[1:]):
                w.add_message(channel + (7 if flip_channel else 0), log_time=1000 * (k + 1),
                              data=line, publish_time=1000 * (k + 1))
        w.finish()
    return path


@pytest.mark.parametrize("case", ["flipped channel id", "no body channel"])
def test_odd_capture_mcaps_are_one_line(session, tmp_path, case):
    path = _capture(tmp_path, session, flip_channel=case == "flipped channel id",
                    topics=("bodies",) if case == "flipped channel id" else ("imu",))
    out = tmp_path / "f.jsonl"
    if case == "no body channel":  # a valid MCAP: inspect says it holds no sensors
        result = kinfuse("inspect", path)
        assert result.exit_code == 0 and result.exception is None, result.output
    else:
        assert "capture.mcap" in one_line_error(kinfuse("inspect", path))
    line = one_line_error(kinfuse("fuse", path, "-e", session["extrinsics"], "-o", out))
    assert "capture.mcap" in line
    assert not out.exists()


def test_calibrate_with_every_joint_at_1e308(session, tmp_path):
    """Was a LinAlgError traceback (and numpy overflow warnings in fuse): positions beyond
    +-1 km are refused by the reader, with the file, the line and the body."""
    import warnings

    for key in ("s0", "s1"):
        lines = session[key].read_bytes().splitlines(keepends=True)
        session[key].write_bytes(lines[0] + b"".join(
            re.sub(rb'"joint_positions":\[\[.*?\]\]', b'"joint_positions":['
                   + b",".join([b"[1e308,1e308,1e308]"] * 32) + b"]", x) for x in lines[1:]))
    out = tmp_path / "e.json"
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        for args in (["calibrate", session["s0"], session["s1"], "-o", out],
                     fuse_args(session, tmp_path / "f.jsonl")):
            line = one_line_error(kinfuse(*args))
            assert "line 2 body 0" in line and "1e+308" in line and "1 km" not in line
    assert not out.exists() and not (tmp_path / "f.jsonl").exists()


def test_a_header_time_offset_beyond_any_clock(session, tmp_path):
    lines = session["s0"].read_bytes().split(b"\n", 1)
    session["s0"].write_bytes(lines[0][:-1] + b',"time_offset_usec":-1000000000000000000}\n'
                              + lines[1])
    line = one_line_error(kinfuse(*fuse_args(session, tmp_path / "f.jsonl")))
    assert "line 1" in line and "time_offset_usec" in line
    assert not (tmp_path / "f.jsonl").exists()


def test_a_byte_order_mark_is_named(session, tmp_path):
    session["s0"].write_bytes(b"\xef\xbb\xbf" + session["s0"].read_bytes())
    for args in (["inspect", session["s0"]], fuse_args(session, tmp_path / "f.jsonl")):
        assert "byte order mark" in one_line_error(kinfuse(*args))


def test_usage_errors_are_one_line():
    for args in (["fuse"], ["fuse", "x", "--bogus"], ["calibrate", "--method"], ["nope"],
                 ["inspect", "--fail-if"]):
        line = one_line_error(kinfuse(*args))
        assert "--help" in line


def test_an_unreadable_file_in_a_session_directory(session, tmp_path):
    """chmod 000 on a body stream: one line naming it. Root reads anything (and this machine's
    interpreter lives under /root, out of nobody's reach): as root, the commands run once as
    root (to load every module they import) and then in process with the effective user
    nobody, in a directory nobody may enter."""
    import contextlib
    import shutil
    import tempfile

    d = Path(tempfile.mkdtemp(prefix="kinfuse-unreadable-"))
    try:
        s = d / "session"
        shutil.copytree(session["session"].parent, s)
        for p in [d, s, *s.rglob("*")]:
            os.chmod(p, 0o777 if p.is_dir() else 0o644)
        runs = (["calibrate", s, "-o", d / "e.json", "--method", "skeleton"],
                ["inspect", s], ["inspect", s / "sensor1.bodies.jsonl"],
                ["fuse", s / "sensor0.bodies.jsonl", s / "sensor1.bodies.jsonl", "-e",
                 s / "truth" / "extrinsics.json", "-o", d / "f.jsonl"])

        @contextlib.contextmanager
        def as_nobody():
            if os.geteuid() != 0:
                yield
                return
            os.setegid(65534)
            os.seteuid(65534)
            try:
                yield
            finally:
                os.seteuid(0)
                os.setegid(0)

        if os.geteuid() == 0:
            for args in runs:
                kinfuse(*args)
            for p in (d / "e.json", d / "f.jsonl"):
                p.unlink(missing_ok=True)
        os.chmod(s / "sensor1.bodies.jsonl", 0)
        for args in runs:
            with as_nobody():
                result = kinfuse(*args)
            line = one_line_error(result)
            assert "sensor1.bodies.jsonl" in line and "permission denied" in line, line
        assert not (d / "e.json").exists() and not (d / "f.jsonl").exists()
    finally:
        shutil.rmtree(d)


def test_full_disk_in_calibrate_report_and_inspect_plot(session, tmp_path):
    disk = tmp_path / "disk"
    if not _tmpfs(disk, "16k"):
        pytest.skip("needs root to mount a small tmpfs")
    try:
        src = ROOT / "sample_data"
        ext = tmp_path / "e.json"
        for args, written in (
                (["calibrate", src / "sensor0.bodies.jsonl", src / "sensor1.bodies.jsonl",
                  "-o", ext, "--method", "skeleton", "--report", disk / "r.png"], [ext]),
                (["inspect", src / "sensor0.bodies.jsonl", "--plot", disk / "p.png"], [])):
            line = one_line_error(kinfuse(*args), code=1)
            assert "No space left on device" in line and str(disk) in line
            assert list(disk.iterdir()) == []
            assert not any(p.exists() for p in written)  # calibrate keeps nothing either
    finally:
        subprocess.run(["umount", str(disk)], check=True)
