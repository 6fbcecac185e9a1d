"""Issue 26 (hardening, second round) and issue 21 items 5-6: outputs that name inputs, outputs
checked before any work, bounded readers, units, degenerate bodies, and the tracebacks found.
Signals and pipes are in test_harden_signals.py."""

from __future__ import annotations

import hashlib
import os
import resource
import subprocess
import sys
from pathlib import Path

import orjson
import pytest
from typer.testing import CliRunner

from kinfuse.cli.app import app
from tests.fuzz.inputs import ROOT, body_stream_lines, make_session

runner = CliRunner()


@pytest.fixture
def session(tmp_path):
    return make_session(tmp_path / "s")


def _digest(paths) -> dict:
    return {str(p): hashlib.sha256(Path(p).read_bytes()).hexdigest() for p in paths}


def _one_line_2(result):
    assert result.exit_code == 2, result.output
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    assert len(result.output.strip().splitlines()) == 1, result.output
    return result.output


def cli(*args, stdin=None, stdout=subprocess.PIPE, limit_mb=None, env=None, timeout=120):
    """kinfuse as a real process (numpy warnings as errors, a memory limit if asked)."""
    def limit():
        if limit_mb:
            resource.setrlimit(resource.RLIMIT_AS, (limit_mb << 20, limit_mb << 20))
    full = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONWARNINGS="error::RuntimeWarning",
                **(env or {}))
    return subprocess.run([sys.executable, "-m", "kinfuse", *map(str, args)], stdin=stdin,
                          stdout=stdout, stderr=subprocess.PIPE, env=full, timeout=timeout,
                          preexec_fn=limit)


# --- 26.1: an output that is an input ----------------------------------------------------------

def _spellings(tmp_path: Path, target: Path) -> dict[str, str]:
    """Other names of `target`: itself, a symlink, a path through `..`, a hard link."""
    link = tmp_path / "link.any"
    link.symlink_to(target)
    hard = tmp_path / "hard.any"
    os.link(target, hard)
    (tmp_path / "sub").mkdir(exist_ok=True)
    return {"same": str(target), "symlink": str(link),
            "dotdot": str(tmp_path / "sub" / ".." / target.relative_to(tmp_path)),
            "hardlink": str(hard)}


@pytest.mark.parametrize("spelling", ["same", "symlink", "dotdot", "hardlink"])
@pytest.mark.parametrize("which", ["s0", "extrinsics", "area"])
def test_fuse_refuses_an_output_that_is_an_input(tmp_path, session, spelling, which):
    area = tmp_path / "s" / "area.json"
    area.write_bytes(b'{"polygon_mm": [[-9000, -9000], [9000, -9000], [9000, 9000]]}')
    target = {"s0": session["s0"], "extrinsics": session["extrinsics"], "area": area}[which]
    out = _spellings(tmp_path, target)[spelling]
    inputs = [session["s0"], session["s1"], session["extrinsics"], area]
    before = _digest(inputs)
    r = runner.invoke(app, ["fuse", str(session["s0"]), str(session["s1"]), "-e",
                            str(session["extrinsics"]), "--area", str(area), "-o", out])
    assert "is the input" in _one_line_2(r)
    assert _digest(inputs) == before


@pytest.mark.parametrize("option", ["-o", "--report"])
def test_calibrate_refuses_to_replace_its_input(tmp_path, session, option):
    before = _digest([session["s0"], session["s1"]])
    outs = {"-o": str(tmp_path / "e.json"), "--report": str(tmp_path / "c.png")}
    outs[option] = _spellings(tmp_path, session["s1"])["symlink"]
    r = runner.invoke(app, ["calibrate", str(session["s0"]), str(session["s1"]), "--method",
                            "skeleton", "-o", outs["-o"], "--report", outs["--report"]])
    assert "is the input" in _one_line_2(r)
    assert _digest([session["s0"], session["s1"]]) == before


def test_a_file_inside_an_input_directory_is_an_input(tmp_path, session):
    d = tmp_path / "s"
    for args in (["calibrate", d, "-o", d / "session.json"],
                 ["calibrate", d, "-o", tmp_path / "sub" / ".." / "s" / "truth" / "people.jsonl"],
                 ["inspect", d, "--plot", d / "sensor0.bodies.jsonl"],
                 ["inspect", session["s0"], "--truth", d, "--plot", d / "truth" / "people.jsonl"]):
        (tmp_path / "sub").mkdir(exist_ok=True)
        before = _digest(p for p in d.rglob("*") if p.is_file())
        r = runner.invoke(app, list(map(str, args)))
        assert "is the input" in _one_line_2(r)
        assert _digest(p for p in d.rglob("*") if p.is_file()) == before


def test_two_outputs_of_one_name(tmp_path, session):
    r = runner.invoke(app, ["calibrate", str(session["s0"]), str(session["s1"]), "-o",
                            str(tmp_path / "x"), "--report", str(tmp_path / "." / "x")])
    assert "also the -o output" in _one_line_2(r)


def test_dev_stdin_is_the_piped_input(session):
    """`cat s0 | kinfuse fuse - s1 -o /dev/stdin` (a pipe: with a file as stdin, a kinfuse
    without the fix would rename its output over the machine's /dev/stdin)."""
    proc = subprocess.Popen([sys.executable, "-m", "kinfuse", "fuse", "-", str(session["s1"]),
                             "-e", str(session["extrinsics"]), "-o", "/dev/stdin"],
                            stdin=subprocess.PIPE, stderr=subprocess.PIPE,
                            env=dict(os.environ, PYTHONPATH=str(ROOT)))
    try:
        _, err = proc.communicate(session["s0"].read_bytes(), timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 2, err
    assert b"is stdin" in err and len(err.splitlines()) == 1


def test_a_descriptor_name_is_written_through_not_replaced(tmp_path, session):
    """`-o /proc/self/fd/1 > f.jsonl` writes f.jsonl; renaming over the name (what a regular
    file's output does) would replace the system's link (/dev/stdout the same way)."""
    out = tmp_path / "f.jsonl"
    with open(out, "wb") as f:
        r = cli("fuse", session["s0"], session["s1"], "-e", session["extrinsics"], "-o",
                "/proc/self/fd/1", stdout=f)
    assert r.returncode == 0, r.stderr
    assert out.read_bytes().startswith(b'{"kinfuse":"fused"')


def test_a_symlinked_output_replaces_its_target(tmp_path, session):
    target = tmp_path / "real.jsonl"
    target.write_text("old")
    link = tmp_path / "latest.jsonl"
    link.symlink_to(target)
    r = runner.invoke(app, ["fuse", str(session["s0"]), str(session["s1"]), "-e",
                            str(session["extrinsics"]), "-o", str(link)])
    assert r.exit_code == 0, r.output
    assert link.is_symlink() and target.read_bytes().startswith(b'{"kinfuse":"fused"')


def test_stdout_appended_to_an_input(session):
    before = _digest([session["s0"]])
    with open(session["s0"], "ab") as out:  # `kinfuse fuse s0 s1 >> s0`
        r = cli("fuse", session["s0"], session["s1"], "-e", session["extrinsics"], stdout=out)
    assert r.returncode == 2 and b"stdout is redirected into the input" in r.stderr
    assert _digest([session["s0"]]) == before


def test_record_refuses_a_directory_that_holds_its_recording(tmp_path):
    d = tmp_path / "rec"
    d.mkdir()
    mkv = d / "sensor0.mkv"
    mkv.write_bytes((ROOT / "tests" / "data" / "recording.mkv").read_bytes())
    r = runner.invoke(app, ["record", "-o", str(d), "--force", str(mkv)])
    assert "holds the input" in _one_line_2(r)
    assert mkv.is_file()


def test_dev_null_and_new_names_are_fine(tmp_path, session):
    r = runner.invoke(app, ["fuse", str(session["s0"]), str(session["s1"]), "-e",
                            str(session["extrinsics"]), "-o", "/dev/null"])
    assert r.exit_code == 0, r.output


# --- 21.6: every output checked before any work -------------------------------------------------

@pytest.mark.parametrize("args, heavy", [
    (["calibrate", "{d}", "-o", "{m}/e.json"], "kinfuse.calibrate"),
    (["calibrate", "{d}", "-o", "{t}/e.json", "--report", "{m}/c.png"], "kinfuse.calibrate"),
    (["inspect", "{d}", "--plot", "{m}/x.png"], "kinfuse.inspect"),
    (["fuse", "{d}/sensor0.bodies.jsonl", "-e", "{d}/truth/extrinsics.json", "-o", "{m}/f.jsonl"],
     "kinfuse.fuse"),
    (["record", "--device", "sim", "-s", "0.2", "--no-depth", "-o", "{m}/a/b"], "kinfuse.record"),
    (["record", "--device", "sim", "-s", "0.2", "--no-depth", "-o", "{m}/../{d}/sensor0.mkv"],
     "kinfuse.record"),
])
def test_a_missing_output_directory_is_refused_before_any_work(tmp_path, session, args, heavy):
    """Refused in one line, exit 2, before the command's library is imported (-X importtime
    lists every module the process imported)."""
    fill = {"d": tmp_path / "s", "m": tmp_path / "missing", "t": tmp_path}
    argv = [a.format(**fill) for a in args]
    r = subprocess.run([sys.executable, "-X", "importtime", "-m", "kinfuse", *argv],
                       capture_output=True, env=dict(os.environ, PYTHONPATH=str(ROOT)), timeout=60)
    err = r.stderr.decode()
    lines = [x for x in err.splitlines() if not x.startswith("import time:")]
    assert r.returncode == 2 and len(lines) == 1 and "does not exist" in lines[0], err[-2000:]
    imported = {x.rsplit("|", 1)[-1].strip() for x in err.splitlines()
                if x.startswith("import time:")}
    assert heavy not in imported and "open3d" not in imported and "matplotlib" not in imported
    assert not (tmp_path / "missing").exists()


def test_a_failed_record_leaves_no_directory(tmp_path):
    from kinfuse.record.session import record_session
    from tests.test_record_session import Scripted

    class Broken(Scripted):
        def __enter__(self):
            raise OSError("the device went away")

    out = tmp_path / "new" / "session"
    with pytest.raises(OSError):
        record_session(Broken(), out)
    assert not (tmp_path / "new").exists()


# --- 26.3: bounded readers ----------------------------------------------------------------------

@pytest.mark.parametrize("args", [
    ["fuse", "{s0}", "{s1}", "-e", "/dev/zero", "-o", "{t}/f.jsonl"],
    ["fuse", "{s0}", "{s1}", "-e", "{e}", "--area", "/dev/zero", "-o", "{t}/f.jsonl"],
    ["calibrate", "/dev/zero", "--method", "manual", "-o", "{t}/m.json"],
])
def test_endless_documents_are_refused_in_bounded_memory(tmp_path, session, args):
    fill = {"s0": session["s0"], "s1": session["s1"], "e": session["extrinsics"], "t": tmp_path}
    r = cli(*[a.format(**fill) for a in args], limit_mb=1024, timeout=120)
    assert r.returncode == 2, r.stderr[-3000:]
    assert len(r.stderr.splitlines()) == 1 and b"larger than" in r.stderr, r.stderr[-3000:]


def test_an_endless_truth_line_is_refused(tmp_path):
    from kinfuse.errors import FormatError
    from kinfuse.io.truth import MAX_LINE_BYTES, TruthReader

    path = tmp_path / "people.jsonl"
    with open(path, "wb") as f:
        f.write(b'{"kinfuse": "truth", "version": 1, "joint_set": "k4abt32", "sensors": []}\n')
        f.write(b" " * (MAX_LINE_BYTES + 10))
    with TruthReader(path) as reader, pytest.raises(FormatError, match="line 2: longer than"):
        list(reader)


def _extrinsics_with(n: int) -> bytes:
    pose = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
    return orjson.dumps({"kinfuse": "extrinsics", "version": 1, "world": {"units": "mm"},
                         "sensors": {f"k{i}": {"sensor_to_world": pose} for i in range(n)}})


def test_too_many_sensors_are_refused(tmp_path):
    from kinfuse.io.extrinsics import MAX_SENSORS

    ext = tmp_path / "e.json"
    ext.write_bytes(_extrinsics_with(1002))
    r = runner.invoke(app, ["inspect", str(ext)])
    assert "more than the" in _one_line_2(r)
    ext.write_bytes(_extrinsics_with(MAX_SENSORS))
    r = runner.invoke(app, ["inspect", str(ext), "--json"])
    assert r.exit_code == 0 and len(orjson.loads(r.output)["pairs"]) == MAX_SENSORS * (
        MAX_SENSORS - 1) // 2
    poses = tmp_path / "poses.yaml"
    poses.write_text("sensors:\n" + "".join(f"  k{i}: {{position_mm: [{i * 100}, 0, 0]}}\n"
                                            for i in range(1002)))
    r = runner.invoke(app, ["calibrate", str(poses), "--method", "manual", "-o",
                            str(tmp_path / "m.json")])
    assert "more than the" in _one_line_2(r)


def test_a_huge_poses_file_is_refused_at_once(tmp_path):
    poses = tmp_path / "poses.json"
    poses.write_bytes(orjson.dumps({"sensors": {f"k{i}": {"position_mm": [i * 100, 0, 0]}
                                                for i in range(100_000)}}))
    r = cli("calibrate", poses, "--method", "manual", "-o", tmp_path / "m.json", limit_mb=1024,
            timeout=60)
    assert r.returncode == 2 and b"larger than 1 MiB" in r.stderr, r.stderr[-2000:]


def test_a_yaml_alias_bomb_is_one_line(tmp_path):
    rows = "\n".join(f"b{i}: &b{i} [" + ", ".join([f"*b{i - 1}"] * 9) + "]" for i in range(1, 9))
    poses = tmp_path / "poses.yaml"
    poses.write_text(f"b0: &b0 [1, 2]\n{rows}\nsensors:\n  k0: {{sensor_to_world: *b8}}\n")
    r = runner.invoke(app, ["calibrate", str(poses), "--method", "manual", "-o",
                            str(tmp_path / "m.json")])
    assert "4x4" in _one_line_2(r)


# --- 26.4: tracebacks ---------------------------------------------------------------------------

def test_extrinsics_that_are_a_directory(tmp_path, session):
    r = runner.invoke(app, ["fuse", str(session["s0"]), "-e", str(tmp_path), "-o",
                            str(tmp_path / "f.jsonl")])
    assert "is a directory" in _one_line_2(r)


def test_record_out_through_a_missing_directory(tmp_path):
    (tmp_path / "existing").write_text("x")
    r = runner.invoke(app, ["record", "--device", "sim", "-s", "0.2", "--no-depth", "-o",
                            str(tmp_path / "missing" / ".." / "existing")])
    _one_line_2(r)
    assert (tmp_path / "existing").read_text() == "x"


@pytest.mark.parametrize("people", ["0", "-0"])
def test_record_a_scene_without_people(tmp_path, people):
    out = tmp_path / "empty"
    r = runner.invoke(app, ["-q", "record", "--device", "sim", "-s", "0.3", "--no-depth",
                            "--people", people, "-o", str(out)])
    assert r.exit_code == 0, (r.output, r.exception)
    assert (out / "session.json").is_file()


def _degenerate(session, tmp_path, every: bool) -> Path:
    lines = body_stream_lines("sensor0", first=1, n=600)
    out = []
    hit = False
    for line in lines:
        rec = orjson.loads(line)
        for b in rec.get("bodies", []):
            if every or not hit:
                b["joint_positions"] = [[-0.0, -0.0, -0.0]] * 32
                hit = True
        out.append(orjson.dumps(rec) + b"\n")
    p = tmp_path / "s" / "sensor0.bodies.jsonl"
    p.write_bytes(b"".join(out))
    s1 = tmp_path / "s" / "sensor1.bodies.jsonl"
    s1.write_bytes(b"".join(body_stream_lines("sensor1", first=1, n=600)))
    return p


def test_a_body_with_every_joint_at_the_origin_is_skipped_with_a_count(tmp_path, session):
    s0 = _degenerate(session, tmp_path, every=False)
    r = runner.invoke(app, ["calibrate", str(s0), str(session["s1"]), "--method", "skeleton",
                            "-o", str(tmp_path / "e.json")])
    assert r.exit_code == 0, (r.output, r.exception)
    assert "dropped 1 body samples whose joints all lie within" in r.output


def test_every_body_degenerate_is_one_line(tmp_path, session):
    s0 = _degenerate(session, tmp_path, every=True)
    r = runner.invoke(app, ["calibrate", str(s0), str(session["s1"]), "--method", "skeleton",
                            "-o", str(tmp_path / "e.json")])
    assert r.exit_code == 2 and "not a person" in r.output, (r.output, r.exception)
    assert not (tmp_path / "e.json").exists()


def test_an_area_at_1e308_is_one_line(tmp_path, session):
    area = tmp_path / "area.json"
    area.write_bytes(b'{"polygon_mm": [[-1e308, -1e308], [1e308, -1e308], [1e308, 1e308]]}')
    r = runner.invoke(app, ["fuse", str(session["s0"]), str(session["s1"]), "-e",
                            str(session["extrinsics"]), "--area", str(area), "-o",
                            str(tmp_path / "f.jsonl")])
    assert "polygon_mm" in _one_line_2(r)


# --- 26.5: units --------------------------------------------------------------------------------

def _with_units(session, tmp_path, units, scale: float) -> Path:
    doc = orjson.loads(session["extrinsics"].read_bytes())
    doc["world"]["units"] = units
    for s in doc["sensors"].values():
        for row in s["sensor_to_world"][:3]:
            row[3] = row[3] * scale
    p = tmp_path / "units.json"
    p.write_bytes(orjson.dumps(doc))
    return p


@pytest.mark.parametrize("units, scale", [("m", 1e-3), ("cm", 0.1), ("mm", 1.0)])
def test_documented_units_are_converted(tmp_path, session, units, scale):
    from kinfuse.io.extrinsics import read_extrinsics

    mm = read_extrinsics(session["extrinsics"])
    other = read_extrinsics(_with_units(session, tmp_path, units, scale))
    assert other.world["units"] == "mm"
    for s in mm.sensors:
        assert abs(other.pose(s) - mm.pose(s)).max() < 1e-6


@pytest.mark.parametrize("units", ["", None, 5, "in", "M", ["mm"]])
def test_other_units_are_refused(tmp_path, session, units):
    ext = _with_units(session, tmp_path, units, 1.0)
    r = runner.invoke(app, ["fuse", str(session["s0"]), str(session["s1"]), "-e", str(ext),
                            "-o", str(tmp_path / "f.jsonl")])
    assert f"{ext}:world.units" in _one_line_2(r)


def test_an_output_written_into_its_session_again_is_not_an_input(tmp_path, session):
    """`calibrate session -o session/extrinsics.json --report session/c.png`, run twice: the
    first run's outputs are not read from the session, so they may be replaced."""
    from kinfuse.cli.paths import check_paths
    from kinfuse.errors import UsageError

    d = tmp_path / "s"
    (d / "extrinsics.json").write_text("{}")
    (d / "c.png").write_bytes(b"png")
    check_paths({"-o": d / "extrinsics.json", "--report": d / "c.png"}, [d])
    with pytest.raises(UsageError, match="is the input"):
        check_paths({"-o": d / "truth" / "extrinsics.json"}, [d])  # truth/ is read whole


def test_export_refuses_to_replace_the_fused_file(tmp_path, session):
    fused = tmp_path / "f.jsonl"
    r = runner.invoke(app, ["-q", "fuse", str(session["s0"]), str(session["s1"]), "-e",
                            str(session["extrinsics"]), "-o", str(fused)])
    assert r.exit_code == 0, r.output
    before = _digest([fused])
    link = tmp_path / "people.csv"
    link.symlink_to(fused)
    r = runner.invoke(app, ["export", str(fused), "--to", "csv", "-o", str(link)])
    assert "is the input" in _one_line_2(r)
    assert _digest([fused]) == before


def test_fuse_events_must_not_be_the_surfaces_file(tmp_path, session):
    surfaces = tmp_path / "surfaces.json"
    surfaces.write_text('{"kinfuse": "surfaces"}')
    before = _digest([surfaces])
    r = runner.invoke(app, ["fuse", str(session["s0"]), str(session["s1"]), "-e",
                            str(session["extrinsics"]), "-o", str(tmp_path / "f.jsonl"),
                            "--surfaces", str(surfaces), "--events",
                            str(tmp_path / "sub" / ".." / "surfaces.json")])
    assert "--events" in _one_line_2(r) and "is the input" in r.output
    assert _digest([surfaces]) == before
