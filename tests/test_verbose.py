"""-v/--verbose: the decisions a user debugging a rig needs, one line each on stderr; the
library reports them through `logging` and never prints; without -v none of them shows."""

from __future__ import annotations

import logging
import re
import signal
from pathlib import Path

import pytest
from typer.testing import CliRunner

from kinfuse.cli.app import app
from tests.live_procs import EXTRINSICS, STREAMS, Procs, endpoint, free_port, listening, wait_for

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sample_data"


def run(args):
    result = CliRunner().invoke(app, [str(a) for a in args], env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    return result.stderr


def test_fuse_verbose_shows_offsets_tracks_and_flips(tmp_path):
    args = ["fuse", *STREAMS, "-e", EXTRINSICS, "-o", tmp_path / "f.jsonl"]
    quiet = run(args)
    loud = run(["-v", *args])
    after = run([*args, "--verbose"])  # after the subcommand, as every global option
    for pattern in (r"^fuse\.pipeline: sensor1: time offset \+0\.0 ms \(header\); the "
                    r"people's motion says [+-]\d+\.\d ms",
                    r"^fuse\.match_tracked: \d+\.\d\d s: person 1 born \(sensor\d body \d",
                    r"^fuse\.match_tracked: \d+\.\d\d s: person 2 born",
                    r"^fuse\.pipeline: \d+\.\d\d s: sensor\d body \d+: left and right swapped"):
        assert re.search(pattern, loud, re.M), loud
        assert re.search(pattern, after, re.M)
        assert not re.search(pattern, quiet, re.M)
    # one line each: every verbose line names the part that decided
    assert all(re.match(r"(fuse|calibrate|record|inspect|io)\.\w+: ", x)
               for x in loud.splitlines() if x not in quiet.splitlines())


def test_paper_matcher_ids_are_logged_too(tmp_path):
    loud = run(["fuse", "-v", *STREAMS, "-e", EXTRINSICS, "-o", tmp_path / "f.jsonl",
                "--matcher", "paper"])
    assert re.search(r"^fuse\.match_paper: \d+\.\d\d s: person 1 born", loud, re.M), loud


def test_calibrate_verbose_shows_stages_and_figures(tmp_path):
    args = ["calibrate", SAMPLE / "sensor0.bodies.jsonl", SAMPLE / "sensor1.bodies.jsonl",
            "-o", tmp_path / "e.json", "--method", "skeleton"]
    quiet, loud = run(args), run(["-v", *args])
    for pattern in (r"^calibrate\.api: method skeleton; skeleton stage: 1 pair",
                    r"^calibrate\.api: skeleton sensor1->sensor0: \d+ instants, rms \d+\.\d mm",
                    r"^calibrate\.api: world floor: floor from spine\+feet"):
        assert re.search(pattern, loud, re.M), loud
        assert not re.search(pattern, quiet, re.M)


def test_the_library_logs_and_does_not_print(tmp_path, caplog, capsys):
    """Called without the CLI: the decisions are log records, nothing on stdout or stderr."""
    from kinfuse.fuse import fuse_streams

    logger = logging.getLogger("kinfuse")
    cli_handlers, logger.handlers = logger.handlers, []  # as if the CLI had never run here
    logger.propagate = True  # caplog listens at the root
    try:
        with caplog.at_level(logging.DEBUG, logger="kinfuse"):
            fuse_streams([str(s) for s in STREAMS], EXTRINSICS, str(tmp_path / "f.jsonl"))
    finally:
        logger.handlers, logger.propagate = cli_handlers, not cli_handlers
    out = capsys.readouterr()
    assert out.out == "" and out.err == ""
    names = {r.name for r in caplog.records}
    assert {"kinfuse.fuse.pipeline", "kinfuse.fuse.match_tracked"} <= names
    assert any("born" in r.getMessage() for r in caplog.records)


@pytest.mark.live
def test_live_verbose_shows_sensors_joining_and_leaving(tmp_path):
    """A replay joins, goes live and leaves: the fuser says so as it happens (its stderr read
    while it runs, then Ctrl-C ends it)."""
    import subprocess
    import sys

    from tests.live_procs import env

    port = free_port()
    log = tmp_path / "stderr.txt"

    def said(pattern) -> bool:
        return re.search(pattern, log.read_text(errors="replace"), re.M) is not None

    with Procs() as procs, open(log, "wb") as err:
        fuser = subprocess.Popen([sys.executable, "-m", "kinfuse", "fuse", "-v", "--subscribe",
                                  "lab", "-e", str(EXTRINSICS), "-o", "-", "--listen",
                                  endpoint(port)], env=env(), stdout=subprocess.DEVNULL,
                                 stderr=err, cwd=ROOT)
        procs.procs.append(fuser)
        assert wait_for(lambda: listening(port), 30)
        pub = procs.start("publish", *STREAMS, "--rig", "lab", "--speed", "0", "--connect",
                          endpoint(port))
        assert procs.wait(pub, 60)[0] == 0
        left = [rf"^fuse\.live: sensor {s}: publisher \S+ left" for s in ("sensor0", "sensor1")]
        assert wait_for(lambda: all(said(p) for p in left), 60), log.read_text()
        fuser.send_signal(signal.SIGINT)
        fuser.wait(60)
    text = log.read_text(errors="replace")
    for sensor in ("sensor0", "sensor1"):
        assert re.search(rf"^fuse\.live: sensor {sensor}: publisher \S+ joined", text, re.M), text
        assert re.search(rf"^fuse\.live: sensor {sensor}: live \(offset learnt from \d+ frames",
                         text, re.M), text
