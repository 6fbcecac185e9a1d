"""Shell completion for bash, zsh and fish, `-V`, and usage errors of one or two lines."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    """`kinfuse` on PATH as a user has it (this checkout, through this interpreter)."""
    bin_dir = tmp_path_factory.mktemp("bin")
    wrapper = bin_dir / "kinfuse"
    wrapper.write_text(f'#!/bin/sh\nexec "{sys.executable}" -m kinfuse "$@"\n')
    wrapper.chmod(0o755)
    return dict(os.environ, PATH=f"{bin_dir}{os.pathsep}{os.environ.get('PATH', '')}",
                PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])),
                COLUMNS="80", TERM="dumb")


def kinfuse(args, env, **extra):
    return subprocess.run(["kinfuse", *args], env=dict(env, **extra), capture_output=True,
                          text=True, timeout=120)


def test_help_lists_the_completion_options(env):
    text = kinfuse(["--help"], env).stdout
    assert "--install-completion" in text and "--show-completion" in text


@pytest.mark.parametrize("shell, marker", [("bash", "complete -o default -F"),
                                           ("zsh", "#compdef kinfuse"),
                                           ("fish", "complete --command kinfuse")])
def test_show_completion_per_shell(env, shell, marker):
    # typer's documented way to name the shell instead of detecting the parent process's
    r = kinfuse(["--show-completion", shell], env,
                _TYPER_COMPLETE_TEST_DISABLE_SHELL_DETECTION="1")
    assert r.returncode == 0, r.stderr
    assert marker in r.stdout
    assert f"_KINFUSE_COMPLETE=complete_{shell}" in r.stdout


@pytest.mark.skipif(shutil.which("bash") is None, reason="no bash")
def test_bash_completion_script_completes_subcommands_and_options(env):
    """The script as bash runs it: source it, then ask its function what `kinfuse fu<TAB>` and
    `kinfuse fuse --mat<TAB>` complete to."""
    script = kinfuse(["--show-completion", "bash"], env,
                     _TYPER_COMPLETE_TEST_DISABLE_SHELL_DETECTION="1").stdout
    probe = script + (
        '\nCOMP_WORDS=(kinfuse fu); COMP_CWORD=1; _kinfuse_completion kinfuse; '
        'printf "%s\\n" "${COMPREPLY[@]}"; echo ---; '
        'COMP_WORDS=(kinfuse fuse --mat); COMP_CWORD=2; _kinfuse_completion kinfuse; '
        'printf "%s\\n" "${COMPREPLY[@]}"\n')
    r = subprocess.run(["bash", "-c", probe], env=env, capture_output=True, text=True, timeout=120)
    first, second = r.stdout.split("---")
    assert first.split() == ["fuse"], r.stdout + r.stderr
    assert second.split() == ["--matcher"], r.stdout + r.stderr


@pytest.mark.parametrize("shell, extra, expect", [
    ("zsh", {"_TYPER_COMPLETE_ARGS": "kinfuse insp"}, '"inspect"'),
    ("fish", {"_TYPER_COMPLETE_ARGS": "kinfuse insp", "_TYPER_COMPLETE_FISH_ACTION": "get-args"},
     "inspect\t"),
])
def test_zsh_and_fish_protocols_complete(env, shell, extra, expect):
    """What the zsh and fish scripts run (see --show-completion): the command itself answers."""
    r = kinfuse([], env, _KINFUSE_COMPLETE=f"complete_{shell}", **extra)
    assert r.returncode == 0, r.stderr
    assert expect in r.stdout


def test_short_version(env):
    r = kinfuse(["-V"], env)
    assert r.returncode == 0
    assert r.stdout.splitlines() == [kinfuse(["--version"], env).stdout.strip()]
    assert r.stdout.startswith("kinfuse ")


@pytest.mark.parametrize("args", [["-X"], ["--bogus"], ["nocommand"], ["fuse", "--bogus"],
                                  ["fuse", "sample_data/sensor0.bodies.jsonl"],
                                  ["inspect"], ["record", "--seed", "x"],
                                  ["calibrate", "sample_data", "--method"]])
def test_usage_errors_are_one_or_two_lines(env, args):
    r = kinfuse(args, env)
    assert r.returncode == 2
    lines = [x for x in r.stderr.splitlines() if x.strip()]
    assert 1 <= len(lines) <= 2, r.stderr
    assert "╭" not in r.stderr and "Traceback" not in r.stderr
    assert lines[0].startswith("error: ")


@pytest.mark.parametrize("shell, installed", [("bash", ".bash_completions/kinfuse.sh"),
                                              ("zsh", ".zfunc/_kinfuse"),
                                              ("fish", ".config/fish/completions/kinfuse.fish")])
def test_install_completion_writes_the_script_for_each_shell(env, tmp_path, shell, installed):
    """Into a home of its own: the script --show-completion prints, where the shell finds it."""
    r = kinfuse(["--install-completion", shell], env, HOME=str(tmp_path),
                _TYPER_COMPLETE_TEST_DISABLE_SHELL_DETECTION="1")
    assert r.returncode == 0, r.stderr
    shown = kinfuse(["--show-completion", shell], env,
                    _TYPER_COMPLETE_TEST_DISABLE_SHELL_DETECTION="1").stdout
    assert (tmp_path / installed).read_text().strip() == shown.strip()
