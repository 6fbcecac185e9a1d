"""Small confusions a newcomer met (issue 21, item 10): the fuse table says what its columns
are; the score's person_frames says why it is not the file's; fuse takes a session directory;
"1 person"; the help and the Makefile agree on the paper scene's people."""

from __future__ import annotations

import re
from pathlib import Path

from typer.testing import CliRunner

from kinfuse.cli.app import app
from kinfuse.cli.console import plural

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sample_data"
STREAMS = [str(p) for p in sorted(SAMPLE.glob("*.bodies.jsonl"))]
TRUTH = str(SAMPLE / "truth" / "extrinsics.json")


def invoke(*args):
    result = CliRunner().invoke(app, [str(a) for a in args], env={"COLUMNS": "100"})
    assert result.exit_code == 0, result.output
    return result


def test_fuse_table_explains_its_columns(tmp_path):
    out = " ".join(invoke("fuse", *STREAMS, "-e", TRUTH, "-o", tmp_path / "f.jsonl").output.split())
    assert "dropped n/f/a/w" in out and "est ms" in out
    assert "dropped n/f/a/w: bodies dropped as nearer than --min-distance / farther than " \
           "--max-range / outside --area / with every joint NONE" in out
    assert "est ms: the offset the people's motion gives" in out


def test_score_person_frames_says_why_it_differs(tmp_path):
    fused = tmp_path / "f.jsonl"
    invoke("-q", "fuse", *STREAMS, "-e", TRUTH, "-o", fused)
    out = " ".join(invoke("inspect", fused, "--truth", SAMPLE).stdout.split())
    file_pf = int(re.search(r"person_frames (\d+)", out).group(1))  # the file's table, first
    m = re.search(r"the file's person_frames \((\d+)\) counts its fused bodies: (\d+) - (\d+) "
                  r"missed", out)
    assert m, out[-600:]
    assert int(m.group(1)) == file_pf
    truth_pf = int(re.search(r"│ person_frames +│ +(\d+) │", invoke(
        "inspect", fused, "--truth", SAMPLE).stdout).group(1))
    assert int(m.group(2)) == truth_pf != file_pf


def test_fuse_takes_a_session_directory(tmp_path):
    a, b = tmp_path / "dir.jsonl", tmp_path / "files.jsonl"
    invoke("-q", "fuse", SAMPLE, "-e", TRUTH, "-o", a)
    invoke("-q", "fuse", *STREAMS, "-e", TRUTH, "-o", b)
    assert a.read_bytes() == b.read_bytes()
    r = CliRunner().invoke(app, ["fuse", str(tmp_path), "-e", TRUTH])
    assert r.exit_code == 2 and "without session.json" in r.output


def test_one_person_is_one_person(tmp_path):
    assert plural(1, "person", "people") == "1 person" and plural(2, "frame") == "2 frames"
    session = tmp_path / "s"
    invoke("-q", "record", "--scene", "paper", "-s", "3", "--no-depth", "-o", session)
    out = invoke("fuse", session, "-e", session / "truth" / "extrinsics.json", "-o",
                 tmp_path / "f.jsonl").output
    assert re.search(r"fused 90 frames \(\d+\.\d s\), 1 person, matcher", out), out


def test_help_and_makefile_agree_on_the_paper_scene():
    from kinfuse.record.sim import SimBackend

    n = len(SimBackend(scene="paper", seconds=1, depth=False).setup.people)
    help_text = " ".join(CliRunner().invoke(app, ["record", "--help"],
                                            env={"COLUMNS": "200"}).output.split())
    assert f"paper (2 sensors, calibration objects, {plural(n, 'person', 'people')}; " \
           "sample_data is --people 2)" in help_text.replace("│ ", "").replace(" │", "")
    make = (ROOT / "Makefile").read_text()
    recipe = make[make.index("sample-data: $(STAMP)"):].split("\n\n")[0]
    assert "--scene paper" in recipe and "--people 2" in recipe
    assert "2 people (the\n# scene has 1 unless --people)" in make and n == 1
