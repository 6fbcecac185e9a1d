"""How the help reads at 80 columns, and the global options after the subcommand."""

from __future__ import annotations

import re
from pathlib import Path

import orjson
import pytest
import typer.main
from typer.testing import CliRunner

from kinfuse.cli import console
from kinfuse.cli.app import app

ROOT = Path(__file__).resolve().parents[1]
COMMANDS = (None, "record", "calibrate", "fuse", "inspect", "publish", "router", "export", "batch")


def render(command, columns=80) -> str:
    args = ([command] if command else []) + ["--help"]
    result = CliRunner().invoke(app, args, env={"COLUMNS": str(columns), "TERM": "dumb"})
    assert result.exit_code == 0, result.output
    return result.output


def click_command(name):
    group = typer.main.get_command(app)
    return group if name is None else group.commands[name]


@pytest.mark.parametrize("command", COMMANDS)
def test_help_reads_well_at_80_columns(command):
    text = render(command)
    assert "<bool>" not in text  # flags must not look as if they take a value
    assert "…" not in text  # nothing cut: option names, table cells
    assert all(len(line) <= 80 for line in text.splitlines())
    usage = next(line for line in text.splitlines() if "Usage:" in line)
    assert not re.search(r"\{|\[\[|\]\.\.\.\]|\.\.\.\]\.\.\.", usage), usage  # {x}..., [[X]...]...
    for param in click_command(command).params:
        if not getattr(param, "hidden", False):
            for opt in (*param.opts, *param.secondary_opts):
                if opt.startswith("-"):
                    assert re.search(rf"(^|\s){re.escape(opt)}(\s|,|$)", text, re.M), opt


@pytest.mark.parametrize("command", COMMANDS[1:])
def test_help_paragraphs_are_reflowed_and_examples_fit(command):
    """Prose paragraphs wrap to the terminal, not to the source's line breaks; every example
    is one line at 80 columns (so that it can be pasted)."""
    cmd = click_command(command)
    wide = render(command, columns=250)
    for paragraph in cmd.help.split("\n\n"):
        if "\n" not in paragraph.strip() and len(paragraph) < 240:
            assert paragraph.strip() in wide  # one line when the terminal is wide enough
    examples = [line for line in render(command).splitlines()
                if line.strip().startswith("kinfuse ")]
    assert examples, f"no examples in `kinfuse {command} --help`"
    for line in examples:
        assert len(line.rstrip()) <= 78, line


def test_global_options_after_the_subcommand(tmp_path, monkeypatch):
    monkeypatch.setitem(console.state, "quiet", False)
    monkeypatch.setitem(console.state, "verbose", False)
    runner = CliRunner()
    poses = str(ROOT / "examples" / "poses.yaml")
    out = tmp_path / "m.json"
    loud = runner.invoke(app, ["calibrate", poses, "-o", str(out), "--method", "manual"])
    assert loud.exit_code == 0, loud.output
    assert "calibration (manual" in loud.stdout and "wrote" in loud.output
    for args in (["-q", "calibrate", poses], ["calibrate", "-q", poses], ["calibrate", poses, "-q"],
                 ["calibrate", poses, "--quiet"]):
        console.state.update(quiet=False, verbose=False)
        quiet = runner.invoke(app, [*args, "-o", str(out), "--method", "manual"])
        assert quiet.exit_code == 0, quiet.output
        assert quiet.output == "", args  # -q: no summary table, no "wrote", before or after
        assert orjson.loads(out.read_bytes())["sensors"].keys() == {"sensor0", "sensor1"}
    console.state.update(quiet=False, verbose=False)
    bad = runner.invoke(app, ["fuse", "-q", "--no-such-flag"])
    assert bad.exit_code == 2 and "No such option" in bad.output and "-q" not in bad.output


def test_a_poses_file_without_method_manual_says_so(tmp_path):
    result = CliRunner().invoke(app, ["calibrate", str(ROOT / "examples" / "poses.yaml"),
                                      "-o", str(tmp_path / "e.json")])
    assert result.exit_code == 2
    assert "unknown file type" in result.output and "--method manual" in result.output
    assert not (tmp_path / "e.json").exists()


def test_inspect_plot_of_an_mkv_says_so_before_any_table(tmp_path):
    result = CliRunner().invoke(app, ["inspect", str(ROOT / "sample_data" / "sensor0.mkv"),
                                      "--plot", str(tmp_path / "top.png")])
    assert result.exit_code == 2 and "nothing to plot" in result.output
    assert result.stdout.strip() == ""  # no summary table first
    assert not (tmp_path / "top.png").exists()
