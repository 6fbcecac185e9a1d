"""Every example in README.md and in each command's --help runs green against sample_data/.

Examples are the lines starting with `kinfuse ` in the README's ```sh blocks and in the
"Examples" block of `kinfuse <command> --help` (rendered at 80 columns, as a user sees it). They
run in order (README first, then `kinfuse --help`, then record, calibrate, fuse, inspect help) in one scratch directory
holding sample_data/, examples/ and an empty out/ (as a clone has them), through bash with
pipefail, so that the outputs of one (out/extrinsics.json, out/fused.jsonl) feed the next as they
would for a user pasting them; they write nothing outside out/. An example
marked "# needs a Kinect", "# needs a running publisher" / "router" or "# runs until Ctrl-C" is
skipped; the test says which.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from kinfuse.cli.app import app

ROOT = Path(__file__).resolve().parents[1]
COMMANDS = ("record", "calibrate", "fuse", "inspect", "publish", "router", "batch",
            "export")
# examples that need what CI lacks, or that run until stopped
MARKERS = ("needs a Kinect", "needs a running publisher", "needs a running router",
           "runs until Ctrl-C")


def readme_examples(text: str) -> list[str]:
    out, in_sh = [], False
    for line in text.splitlines():
        if line.startswith("```"):
            in_sh = line.strip() in ("```sh", "```bash", "```console") and not in_sh
            continue
        if in_sh and line.startswith("kinfuse "):
            out.append(line.strip())
    return out


def help_text(command: str | None, columns: int = 80) -> str:
    args = ([command] if command else []) + ["--help"]
    result = CliRunner().invoke(app, args, env={"COLUMNS": str(columns), "TERM": "dumb"})
    assert result.exit_code == 0, result.output
    return result.output


def help_examples(text: str) -> list[str]:
    """The `kinfuse ...` lines of the help's Examples block (before the first option panel)."""
    body = text.split("╭", 1)[0]
    return [line.strip() for line in body.splitlines() if line.strip().startswith("kinfuse ")]


def all_examples() -> list[tuple[str, str]]:
    found = [("README.md", e) for e in readme_examples((ROOT / "README.md").read_text())]
    for command in (None, *COMMANDS):
        found += [(f"kinfuse {command or ''} --help", e) for e in help_examples(help_text(command))]
    return found


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    """A directory like the repository root for a user: sample_data/, examples/, and `kinfuse`
    on PATH (this checkout's package, through this interpreter)."""
    work = tmp_path_factory.mktemp("examples")
    for name in ("sample_data", "examples"):
        (work / name).symlink_to(ROOT / name, target_is_directory=True)
    (work / "out").mkdir()  # in the repository, kept empty by its .gitignore
    bin_dir = work / ".bin"
    bin_dir.mkdir()
    wrapper = bin_dir / "kinfuse"
    wrapper.write_text(f'#!/bin/sh\nexec "{sys.executable}" -m kinfuse "$@"\n')
    wrapper.chmod(0o755)
    env = dict(os.environ, PATH=f"{bin_dir}{os.pathsep}{os.environ.get('PATH', '')}",
               PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])),
               COLUMNS="80", KINFUSE_K4ABT_LIB=str(work / "no-body-tracking-sdk.so"))
    return work, env


def run_example(command: str, cwd: Path, env: dict) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", "-o", "pipefail", "-c", command], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=600)


def test_the_repository_has_out_and_ignores_what_is_in_it():
    assert (ROOT / "out" / ".gitignore").read_text().split() == ["*", "!.gitignore"]


@pytest.mark.parametrize("command", (None, *COMMANDS))
def test_help_examples_are_not_wrapped(command):
    """An example the help wraps at 80 columns cannot be pasted: every one is a line of the
    command's own help text, whole."""
    import typer.main

    group = typer.main.get_command(app)
    source = (group if command is None else group.commands[command]).help
    for example in help_examples(help_text(command)):
        assert any(line.strip() == example for line in source.splitlines()), example


def test_every_command_has_runnable_examples():
    for command in (None, *COMMANDS):
        examples = help_examples(help_text(command))
        runnable = [e for e in examples if not any(m in e for m in MARKERS)]
        assert runnable, f"`kinfuse {command} --help` has no example that runs without hardware"
    assert len(readme_examples((ROOT / "README.md").read_text())) >= 10


def test_a_broken_example_fails(scratch):
    """The harness can fail: a bad option, a missing input, a failure inside a pipe."""
    work, env = scratch
    for broken in ("kinfuse inspect sample_data --no-such-option",
                   "kinfuse fuse sample_data/*.bodies.jsonl -e no-such-extrinsics.json",
                   "kinfuse inspect no-such-file.mkv --json | jq .serial"):
        assert run_example(broken, work, env).returncode != 0, broken


def test_readme_and_help_examples_run(scratch):
    work, env = scratch
    done: set[str] = set()
    failures, skipped = [], []
    for source, example in all_examples():
        if any(m in example for m in MARKERS):
            skipped.append(example)
            continue
        command = re.sub(r"\s+#[^'\"]*$", "", example)  # without its trailing comment
        if command in done:  # the README and --help share some examples: same command, same result
            continue
        done.add(command)
        result = run_example(example, work, env)
        if result.returncode != 0 or "Traceback" in result.stderr:
            tail = "\n".join(result.stderr.strip().splitlines()[-5:])
            failures.append(f"{source}: {example}\n  exit {result.returncode}: {tail}")
    assert not failures, "examples that fail when pasted:\n" + "\n".join(failures)
    stray = sorted(str(p.relative_to(work)) for p in work.iterdir()
                   if p.name not in ("sample_data", "examples", "out", ".bin"))
    assert not stray, f"examples wrote outside out/: {stray}"
    assert len(done) >= 10
    assert all(re.search(r"needs a (Kinect|running publisher|running router)|runs until Ctrl-C",
                         s) for s in skipped)


# --- the README's live rig, as pasted -----------------------------------------------------------

LIVE_LOCK = Path("/tmp/kinfuse-readme-live.lock")


def _live_block(examples: list[str]) -> tuple[str, list[str]]:
    """The README's publisher (`kinfuse publish ... --listen ...`, runs until Ctrl-C) and the
    lines after it that need it."""
    i = next(i for i, e in enumerate(examples)
             if e.startswith("kinfuse publish ") and "--listen" in e and "Ctrl-C" in e)
    after = [e for e in examples[i + 1:i + 4] if "needs a running publisher" in e]
    return examples[i], after


def _port_of(example: str) -> int:
    return int(re.search(r"tcp/127\.0\.0\.1:(\d+)", example).group(1))


def _listening(port: int) -> bool:
    import socket

    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


def _wait(predicate, timeout: float) -> bool:
    import time

    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.1)
    return False


@pytest.mark.live
def test_readme_live_examples_run_as_pasted(scratch):
    """The live rig of the README, as written (its endpoints included, 127.0.0.1 only): the
    publisher first, the fuser connects to it and stops by --seconds, the live output is scored
    against the truth, then Ctrl-C ends the publisher with a summary (exit 130, no `error:`).
    The README's endpoints are fixed ports: a lock serialises concurrent runs of this test and
    it waits for the port to be free (another program holding it is a failure to report)."""
    import fcntl
    import signal

    work, env = scratch
    publisher, after = _live_block(readme_examples((ROOT / "README.md").read_text()))
    assert len(after) == 2 and "--connect" in after[0] and "--truth" in after[1], after
    port = _port_of(publisher)
    assert port == _port_of(after[0])  # they meet: the fuser connects where the publisher listens
    made = work / "out" / "extrinsics.json"
    if not made.exists():  # the README's calibrate example makes it
        made.write_bytes((ROOT / "sample_data" / "truth" / "extrinsics.json").read_bytes())
    with open(LIVE_LOCK, "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        assert _wait(lambda: not _listening(port), 120), f"port {port} is held by another program"
        pub = subprocess.Popen(["bash", "-c", f"exec {publisher}"], cwd=work, env=env,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            assert _wait(lambda: _listening(port) or pub.poll() is not None, 60), publisher
            assert pub.poll() is None, pub.stderr.read()
            fused = run_example(after[0], work, env)
            assert fused.returncode == 0, fused.stderr
            assert "error" not in fused.stderr.lower(), fused.stderr
            pasted = run_example(after[1], work, env)
            assert pasted.returncode == 0, pasted.stderr
            scored = run_example(re.sub(r"\s+#[^'\"]*$", "", after[1]) + " --json", work, env)
            assert scored.returncode == 0, scored.stderr
            import json

            score = json.loads(scored.stdout.strip().splitlines()[-1])
            assert score["kind"] == "score" and score["person_frames"] > 0, score
            assert score["mpjpe_fused_mm"] == score["mpjpe_fused_mm"]  # a number, not NaN
        finally:
            if pub.poll() is None:
                pub.send_signal(signal.SIGINT)
            try:
                out, err = pub.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                pub.kill()
                out, err = pub.communicate()
    assert pub.returncode == 130, err
    assert "error:" not in err and "Traceback" not in err, err
    assert "stopped by SIGINT" in err and "published rig lab" in err, err
    assert "nobody subscribed" not in err, err  # the fuser took its frames
