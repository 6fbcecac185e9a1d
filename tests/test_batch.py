"""`kinfuse batch`: sessions calibrated and fused locally and on Dask with the same bytes as the
single commands, isolated failures, resumable, killed workers retried."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import orjson
import pytest

from kinfuse.batch import plan_batch, run_batch
from kinfuse.errors import UsageError
from tests.fuzz.process import children

KINFUSE = [sys.executable, "-m", "kinfuse"]
WAIT_S = 120  # bound on waiting for an event from a batch running in another process


def _kinfuse(*args, **kw):
    return subprocess.run([*KINFUSE, *map(str, args)], capture_output=True, text=True,
                          timeout=300, **kw)


@pytest.fixture(scope="module")
def sessions(tmp_path_factory) -> dict[str, Path]:
    """Two small simulated sessions and a third whose body stream is cut mid-line."""
    root = tmp_path_factory.mktemp("sessions")
    out = {}
    for name, seed in (("alpha", 1), ("beta", 2)):
        r = _kinfuse("-q", "record", "--device", "sim", "--scene", "paper", "-s", 3,
                     "--no-depth", "--seed", seed, "-o", root / name)
        assert r.returncode == 0, r.stderr
        out[name] = root / name
    bad = root / "broken"
    shutil.copytree(out["alpha"], bad)
    stream = bad / "sensor1.bodies.jsonl"
    data = stream.read_bytes()
    stream.write_bytes(data[: len(data) // 2] + b'{"timestamp_usec": oops\n')
    out["broken"] = bad
    return out


def _statuses(out_dir: Path) -> dict[str, str]:
    doc = orjson.loads((out_dir / "batch.json").read_bytes())
    assert doc["kinfuse"] == "batch" and doc["version"] == 1
    return {n: s["status"] for n, s in doc["sessions"].items()}


def test_batch_equals_the_single_commands_isolates_failures_and_resumes(sessions, tmp_path):
    out = tmp_path / "study"
    r = _kinfuse("-q", "batch", sessions["alpha"], sessions["broken"], sessions["beta"],
                 "-o", out, "--calibrate", "skeleton", "-j", 2)
    assert r.returncode == 1, r.stderr  # one failed: exit 1 at the end, the others done
    assert _statuses(out) == {"alpha": "ok", "broken": "failed", "beta": "ok"}
    doc = orjson.loads((out / "batch.json").read_bytes())
    error = doc["sessions"]["broken"]["error"]
    assert "sensor1.bodies.jsonl" in error and "\n" not in error
    assert not (out / "broken" / "summary.json").exists()

    single = tmp_path / "single"
    single.mkdir()
    ext = single / "e.json"
    assert _kinfuse("-q", "calibrate", sessions["alpha"], "-o", ext,
                    "--method", "skeleton").returncode == 0
    streams = sorted(sessions["alpha"].glob("*.bodies.jsonl"))
    assert _kinfuse("-q", "fuse", *streams, "-e", ext, "-o", single / "f.jsonl").returncode == 0
    assert (out / "alpha" / "extrinsics.json").read_bytes() == ext.read_bytes()
    assert (out / "alpha" / "fused.jsonl").read_bytes() == (single / "f.jsonl").read_bytes()
    summary = orjson.loads((out / "alpha" / "summary.json").read_bytes())
    assert summary["fuse"]["frames"] > 0 and summary["calibration"]["method"] == "skeleton"

    again = _kinfuse("-q", "batch", sessions["alpha"], sessions["broken"], sessions["beta"],
                     "-o", out, "--calibrate", "skeleton")
    assert again.returncode == 1
    assert _statuses(out) == {"alpha": "skipped", "broken": "failed", "beta": "skipped"}
    changed = _kinfuse("-q", "batch", sessions["alpha"], "-o", out, "--calibrate", "skeleton",
                       "--fuse-options", "--matcher paper")
    assert changed.returncode == 0 and _statuses(out) == {"alpha": "ok"}  # options changed

    table = _kinfuse("inspect", out, "--json")
    assert table.returncode == 0, table.stderr
    study = orjson.loads(table.stdout.splitlines()[0])
    assert study["kind"] == "batch" and [r["session"] for r in study["rows"]] == ["alpha"]
    assert study["rows"][0]["frames"] == summary["fuse"]["frames"]


def test_dask_gives_the_same_bytes_as_local_processes(sessions, tmp_path):
    distributed = pytest.importorskip("distributed")
    local = run_batch(plan_batch([sessions["alpha"]], tmp_path / "local", method="skeleton"),
                      workers=1)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                                  host="127.0.0.1", dashboard_address=None) as cluster:
        on_dask = run_batch(plan_batch([sessions["alpha"], sessions["broken"]],
                                       tmp_path / "dask", method="skeleton"),
                            dask=cluster.scheduler_address)
    assert local["alpha"]["status"] == on_dask["alpha"]["status"] == "ok"
    assert on_dask["broken"]["status"] == "failed"
    for name in ("extrinsics.json", "fused.jsonl"):
        assert (tmp_path / "local" / "alpha" / name).read_bytes() == \
            (tmp_path / "dask" / "alpha" / name).read_bytes()


def _session_process(batch: subprocess.Popen) -> int:
    """The pid of a running session: a grandchild of the batch (its forkserver's child)."""
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline and batch.poll() is None:
        for child in children(batch.pid):
            grandchildren = children(child)
            if grandchildren:
                return grandchildren[0]
        time.sleep(0.05)
    raise AssertionError("no session process appeared")


@pytest.mark.parametrize("retry", [0, 1])
def test_a_killed_worker_is_retried_only_when_asked(sessions, tmp_path, retry):
    out = tmp_path / "study"
    batch = subprocess.Popen([*KINFUSE, "-q", "batch", str(sessions["alpha"]), "-o", str(out),
                              "--calibrate", "skeleton", "--retry", str(retry)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        os.kill(_session_process(batch), signal.SIGKILL)
        _, err = batch.communicate(timeout=WAIT_S * 2)
    finally:
        batch.kill()
    doc = orjson.loads((out / "batch.json").read_bytes())["sessions"]["alpha"]
    if retry:
        assert batch.returncode == 0, err
        assert doc["status"] == "ok" and doc["attempts"] == 2
    else:
        assert batch.returncode == 1
        assert doc["status"] == "failed" and "SIGKILL" in doc["error"]


def test_a_killed_batch_leaves_whole_results_and_resumes(sessions, tmp_path):
    out = tmp_path / "study"
    args = [*KINFUSE, "-q", "batch", str(sessions["alpha"]), str(sessions["beta"]), "-o",
            str(out), "--calibrate", "skeleton", "-j", "1"]
    batch = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                             start_new_session=True)
    try:
        deadline = time.monotonic() + WAIT_S
        while not (out / "alpha" / "summary.json").exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        _session_process(batch)  # beta is under way
        os.killpg(batch.pid, signal.SIGKILL)
        batch.wait(timeout=WAIT_S)
    finally:
        if batch.poll() is None:
            os.killpg(batch.pid, signal.SIGKILL)
    assert (out / "alpha" / "summary.json").exists()
    assert not (out / "beta" / "summary.json").exists()
    r = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert _statuses(out) == {"alpha": "skipped", "beta": "ok"}
    assert not [p for p in out.rglob("*") if p.name.endswith(".partial")]


def test_refused_before_any_work(sessions, tmp_path):
    twin = tmp_path / "x" / "alpha"
    shutil.copytree(sessions["alpha"], twin)
    with pytest.raises(UsageError, match="same name"):
        plan_batch([sessions["alpha"], twin], tmp_path / "out")
    for bad in ("-o x.jsonl", "--output=x.jsonl", "-e e.json", "some.bodies.jsonl",
                "--subscribe lab", "--matcher nope"):
        r = _kinfuse("batch", sessions["alpha"], "-o", tmp_path / "out", "--fuse-options", bad)
        assert r.returncode == 2, (bad, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not (tmp_path / "out").exists()
    r = _kinfuse("batch", tmp_path, "-o", tmp_path / "out")
    assert r.returncode == 2 and "session.json" in r.stderr
