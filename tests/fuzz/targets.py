"""Fuzz targets: per reader and per subcommand, a case maker `(rng, base, work) -> (argv,
outputs)`. `base` holds pristine real inputs (made once by `make_base`), `work` is an empty
directory for the case's mutated files and outputs."""

from __future__ import annotations

import random
import shutil
from pathlib import Path

from tests.fuzz.harness import mutate, mutate_file, odd_option_value, odd_path, run
from tests.fuzz.inputs import DATA, SAMPLE, make_session

MANUAL_YAML = b"""sensors:
  sensor0: {position_mm: [0, 0, 1500], yaw_deg: 0, pitch_deg: -10, roll_deg: 0}
  sensor1: {position_mm: [3000, 2000, 1500], yaw_deg: 200, pitch_deg: -5, roll_deg: 1}
"""


def make_base(d: Path) -> dict[str, Path]:
    """Real inputs and the outputs kinfuse writes of them (each made by the CLI itself)."""
    base = make_session(d / "session")
    s0, s1, ext = base["s0"], base["s1"], base["extrinsics"]
    base["session_dir"] = d / "session"
    for name, args in {
        "fused_jsonl": ["fuse", s0, s1, "-e", ext, "-o", d / "fused.jsonl"],
        "fused_mcap": ["fuse", s0, s1, "-e", ext, "-o", d / "fused.mcap", "--with-inputs"],
    }.items():
        r = run(["-q", *map(str, args)], time_bound_s=120)
        assert r.exit_code == 0 and r.exception is None, (r.output, r.exception)
        base[name] = Path(args[-1] if args[-1] != "--with-inputs" else args[-2])
    base["capture_mcap"] = _capture_mcap(d / "capture.mcap", s0, s1)
    base["k4abt_json"] = DATA / "fmt_offline_processor.json"
    base["ntu"] = DATA / "fmt_ntu.skeleton"
    base["mkv"] = DATA / "recording.mkv"
    base["manual"] = d / "poses.yaml"
    base["manual"].write_bytes(MANUAL_YAML)
    base["truth_people"] = SAMPLE / "truth" / "people.jsonl"
    long = make_session(d / "long", frames=300)  # ~2 MB: a fuse's output fills a pipe
    base["l0"], base["l1"] = long["s0"], long["s1"]
    base["sample"] = SAMPLE
    return base


def _capture_mcap(path: Path, *streams: Path) -> Path:
    from kinfuse.io import open_stream
    from kinfuse.io.mcap import McapCaptureWriter

    with McapCaptureWriter(path) as w:
        opened = [open_stream(s) for s in streams]
        for s in opened:
            w.add_sensor(s.info.sensor, joint_set_=s.info.joint_set)
        for s in opened:
            with s:
                for frame in s:
                    w.write_bodies(s.info.sensor, frame)
    return path


def _s(*parts) -> list[str]:
    return [str(p) for p in parts]


def _copy(base: dict, key: str, work: Path, name: str | None = None) -> Path:
    dst = work / (name or base[key].name)
    shutil.copy(base[key], dst)
    return dst


def _mutated(rng, base, key, work, name=None, binary=False) -> Path:
    return mutate_file(rng, base[key], work / (name or base[key].name), binary)


# --- readers ---------------------------------------------------------------------------------

def bodies_jsonl(rng: random.Random, base: dict, work: Path):
    bad = _mutated(rng, base, "s0", work)
    other = _copy(base, "s1", work)
    out = work / rng.choice(["f.jsonl", "f.mcap"])
    how = rng.randrange(4)
    if how == 0:
        return _s("inspect", bad), []
    if how == 1:
        return _s("inspect", bad, "--plot", work / "p.png"), [work / "p.png"]
    if how == 2:
        return _s("calibrate", bad, other, "-o", work / "e.json", "--method", "skeleton"), \
            [work / "e.json"]
    return _s("fuse", bad, other, "-e", base["extrinsics"], "-o", out), [out]


def k4abt_json(rng, base, work):
    bad = _mutated(rng, base, "k4abt_json", work, "sensor0.json")
    if rng.random() < 0.5:
        return _s("inspect", bad, "--json"), []
    out = work / "f.jsonl"
    return _s("fuse", bad, "-e", base["extrinsics"], "-o", out), [out]


def ntu(rng, base, work):
    bad = _mutated(rng, base, "ntu", work, "sensor0.skeleton")
    if rng.random() < 0.5:
        return _s("inspect", bad), []
    out = work / "f.jsonl"
    return _s("fuse", bad, "-e", base["extrinsics"], "-o", out), [out]


def capture_mcap(rng, base, work):
    bad = _mutated(rng, base, "capture_mcap", work, binary=rng.random() < 0.7)
    if rng.random() < 0.4:
        return _s("inspect", bad), []
    out = work / "f.jsonl"
    return _s("fuse", bad, "-e", base["extrinsics"], "-o", out), [out]


def mkv(rng, base, work):
    bad = _mutated(rng, base, "mkv", work, binary=True)
    return _s("inspect", bad, *(["--json"] if rng.random() < 0.5 else [])), []


def extrinsics(rng, base, work):
    bad = _mutated(rng, base, "extrinsics", work)
    if rng.random() < 0.4:
        return _s("inspect", bad), []
    out = work / "f.jsonl"
    return _s("fuse", base["s0"], base["s1"], "-e", bad, "-o", out), [out]


def fused_jsonl(rng, base, work):
    bad = _mutated(rng, base, "fused_jsonl", work)
    how = rng.randrange(3)
    if how == 0:
        return _s("inspect", bad), []
    if how == 1:
        return _s("inspect", bad, "--truth", base["session_dir"]), []
    return _s("inspect", bad, "--plot", work / "p.png"), [work / "p.png"]


def fused_mcap(rng, base, work):
    bad = _mutated(rng, base, "fused_mcap", work, binary=rng.random() < 0.7)
    if rng.random() < 0.5:
        return _s("inspect", bad), []
    return _s("inspect", bad, "--truth", base["session_dir"]), []


def session_json(rng, base, work):
    d = work / "session"
    shutil.copytree(base["session_dir"], d)
    mutate_file(rng, base["session"], d / "session.json")
    how = rng.randrange(4)
    if how == 0:
        return _s("inspect", d), []
    if how == 1:
        return _s("inspect", d, "--plot", work / "p.png"), [work / "p.png"]
    if how == 2:
        return _s("inspect", base["fused_jsonl"], "--truth", d), []
    return _s("calibrate", d, "-o", work / "e.json", "--method", "skeleton"), [work / "e.json"]


def manual_poses(rng, base, work):
    bad = _mutated(rng, base, "manual", work)
    out = work / "e.json"
    return _s("calibrate", bad, "-o", out, "--method", "manual"), [out]


def truth(rng, base, work):
    d = work / "session"
    shutil.copytree(base["session_dir"], d)
    mutate_file(rng, base["truth_people"], d / "truth" / "people.jsonl")
    return _s("inspect", base["fused_jsonl"], "--truth", d), []


# --- subcommands' arguments -------------------------------------------------------------------

def fuse_args(rng, base, work):
    out = odd_path(rng, work) if rng.random() < 0.3 else str(work / rng.choice(["f.jsonl",
                                                                                "f.mcap"]))
    argv = ["fuse", str(base["s0"]), str(base["s1"]), "-e", str(base["extrinsics"]), "-o", out]
    options = ["--max-gap", "--weights", "--rate", "--time-offset", "--min-distance",
               "--max-range", "--matcher", "--isolated", "--reference", "--area"]
    for opt in rng.sample(options, rng.randint(1, 3)):
        if opt == "--area":
            area = work / "area.json"
            area.write_bytes(mutate(rng, b'{"polygon_mm": [[-5000, -5000], [5000, -5000], '
                                         b'[5000, 5000], [-5000, 5000]]}'))
            argv += [opt, str(area)]
        else:
            argv += [opt, rng.choice([odd_option_value(rng), "sensor0", "paper", "drop"])]
    if rng.random() < 0.2:
        argv.append("--with-inputs")
    if rng.random() < 0.1:
        argv[1] = argv[2]  # the same sensor twice
    return argv, ([Path(out)] if out not in ("", "/dev/null") and not out.endswith("/") else [])


def inspect_args(rng, base, work):
    pick = rng.sample(["s0", "s1", "extrinsics", "fused_jsonl", "fused_mcap", "capture_mcap",
                       "session_dir", "k4abt_json", "ntu"], rng.randint(1, 3))
    argv = ["inspect", *[str(base[k]) for k in pick]]
    outputs = []
    if rng.random() < 0.4:
        plot = odd_path(rng, work) if rng.random() < 0.3 else str(work / "p.png")
        argv += ["--plot", plot]
        if plot and not plot.endswith("/") and plot != "/dev/null":
            outputs.append(Path(plot))
    if rng.random() < 0.4:
        argv += ["--truth", rng.choice([str(base["session_dir"]), str(work), str(base["s0"])])]
    if rng.random() < 0.3:
        argv += ["--fail-if", rng.choice(["duplicate_rate>0.005", "x>1", "nan", "", "[/x]",
                                          "duplicate_rate>nan", "mpjpe_mm<1e308"])]
    if rng.random() < 0.3:
        argv.append("--json")
    return argv, outputs


def calibrate_args(rng, base, work):
    out = odd_path(rng, work) if rng.random() < 0.3 else str(work / "e.json")
    inputs = rng.choice([[base["s0"], base["s1"]], [base["manual"]], [base["s0"]], [base["s0"],
                         base["s0"]]])
    argv = ["calibrate", *map(str, inputs), "-o", out]
    for opt in rng.sample(["--method", "--reference", "--world", "--time-offset", "--body",
                           "--report", "--board", "--square-mm"], rng.randint(1, 3)):
        value = rng.choice([odd_option_value(rng), "skeleton", "manual", "sensor0", "floor",
                            "sensor", str(work / "r.png"), "9x6"])
        argv += [opt, value]
    outputs = [Path(out)] if out not in ("", "/dev/null") and not out.endswith("/") else []
    if "--report" in argv:
        rep = argv[argv.index("--report") + 1]
        if rep and not rep.endswith("/") and rep != "/dev/null":
            outputs.append(Path(rep))
    return argv, outputs


def record_args(rng, base, work):
    out = work / "rec"
    argv = ["record", "--device", "sim", "--scene", rng.choice(["paper", "walk", "x", "[/x]"]),
            "--seconds", rng.choice(["0.2", "0.3", "0", "nan", "-1", "abc"]), "--no-depth",
            "--out", rng.choice([str(out), "", str(base["s0"]), str(work / "a" / "b")])]
    for opt in rng.sample(["--seed", "--people", "--sensors", "--clock-offset", "--fps",
                           "--depth-fps", "--sync-delay", "--force"], rng.randint(0, 2)):
        if opt == "--force":
            argv.append(opt)
        else:
            argv += [opt, rng.choice([odd_option_value(rng), "1", "2", "3", "sensor0=160"])]
    return argv, []


def export_args(rng, base, work):
    src = (_mutated(rng, base, rng.choice(["fused_jsonl", "fused_mcap"]), work)
           if rng.random() < 0.5 else base[rng.choice(["fused_jsonl", "fused_mcap"])])
    fmt = rng.choice(["csv", "trc", "c3d", "bvh", "xls", ""])
    out = odd_path(rng, work) if rng.random() < 0.3 else str(work / f"out.{fmt or 'x'}")
    argv = ["export", str(src), "--to", fmt, "-o", out]
    for opt in rng.sample(["--person", "--rate", "--wide"], rng.randint(0, 2)):
        if opt == "--wide":
            argv.append(opt)
        else:
            argv += [opt, rng.choice([odd_option_value(rng), "1", "2", "7", "15", "0.5"])]
    return argv, ([Path(out)] if out not in ("", "/dev/null") and not out.endswith("/") else [])


READERS = {f.__name__: f for f in (bodies_jsonl, k4abt_json, ntu, capture_mcap, mkv, extrinsics,
                                   fused_jsonl, fused_mcap, session_json, manual_poses, truth)}
SUBCOMMANDS = {f.__name__: f for f in (fuse_args, inspect_args, calibrate_args, record_args,
                                        export_args)}
TARGETS = {**READERS, **SUBCOMMANDS}
