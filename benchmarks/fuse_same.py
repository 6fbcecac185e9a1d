"""Does a change to fuse keep its output? Fuse the benchmark scenes with two checkouts and compare.

    python -m benchmarks.fuse_same scenes DIR            # simulate the scenes into DIR
    python -m benchmarks.fuse_same fuse DIR OUT          # fuse them with the kinfuse on the path
    python -m benchmarks.fuse_same compare OUT_A OUT_B   # exit 1 unless they agree

The scenes are bench_fuse's (exercise, stepback, facing with 3 people, the 3-sensor crowd; 20 s,
seed 1), the simulator's realistic tracking model on facing and stepback (whole-track flips,
ghosts, id swaps), the 2-sensor x 6-person crowd written by json.dumps (bench_startup's speed
input) and sample_data; each in the floor and the sensor world, with the tracked matcher,
`--matcher paper` and `--paper-exact`, JSONL, and an MCAP with inputs of the crowd. Each fuse is
the real command in a fresh interpreter (`python -m kinfuse fuse`), so "before" can be a plain
copy of an older commit (`git archive COMMIT | tar -x -C /tmp/before`, then PYTHONPATH=/tmp/before).

Agree means: the same files, the same header, and per frame the same timestamp, ids, sources,
flags and confidences, positions within 0.01 mm and orientations within 1e-6 (the issue's bar
for array fusion: summation order may change the last bits); byte-identical files are reported
as such.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import orjson

ROOT = Path(__file__).resolve().parent.parent
SCENES = {  # name: (scene, simulate options)
    "exercise": ("exercise", {}),
    "stepback": ("stepback", {}),
    "facing": ("facing", {"people": 3}),
    "crowd3": ("crowd", {}),
    "facing-realistic": ("facing", {"people": 3, "tracking": "realistic"}),
    "stepback-realistic": ("stepback", {"tracking": "realistic"}),
    "crowd2x6": ("crowd", {"sensors": 2, "people": 6}),
}
SECONDS = 20.0
MATCHERS = {"tracked": [], "paper": ["--matcher", "paper"],
            "paper-exact": ["--matcher", "paper", "--paper-exact"]}
POS_TOL_MM = 0.01
QUAT_TOL = 1e-6


def make_scenes(d: Path) -> None:
    from benchmarks.bench_fuse import _write_sim_session, sensor_world
    from benchmarks.bench_startup import rewrite_json_dumps
    from kinfuse.io.extrinsics import read_extrinsics, write_extrinsics

    for name, (scene, options) in SCENES.items():
        where = d / name
        try:
            paths = _write_sim_session(scene, SECONDS, 1, where, **options)
        except Exception as e:  # noqa: BLE001 - a scene this simulator lacks is skipped
            print(f"skipped {name}: {e}", file=sys.stderr)
            continue
        if name == "crowd2x6":
            dumped = rewrite_json_dumps(paths, where / "dumps")
            for p, q in zip(paths, dumped, strict=True):
                os.replace(q, p)
            (where / "dumps").rmdir()
        ext = read_extrinsics(where / "truth" / "extrinsics.json")
        write_extrinsics(where / "floor.json", ext)
        write_extrinsics(where / "sensor.json", sensor_world(ext, paths[0].name.split(".")[0]))
    sample = ROOT / "sample_data"
    if sample.is_dir():
        where = d / "sample_data"
        where.mkdir(parents=True, exist_ok=True)
        for p in sample.glob("*.bodies.jsonl"):
            (where / p.name).write_bytes(p.read_bytes())
        ext = next(iter(sorted(sample.glob("**/extrinsics*.json"))), None)
        if ext is not None:
            (where / "floor.json").write_bytes(ext.read_bytes())


def fuse_all(d: Path, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    for where in sorted(p for p in d.iterdir() if p.is_dir()):
        inputs = sorted(str(p.resolve()) for p in where.glob("*.bodies.jsonl"))
        for world in ("floor", "sensor"):
            ext = where / f"{world}.json"
            if not ext.exists():
                continue
            for label, args in MATCHERS.items():
                target = out / f"{where.name}.{world}.{label}.jsonl"
                _fuse(inputs, ext.resolve(), target.resolve(), args)
        if where.name == "crowd2x6":
            _fuse(inputs, (where / "floor.json").resolve(),
                  (out / "crowd2x6.floor.tracked.mcap").resolve(),
                  ["--with-inputs"])


def _fuse(inputs, ext, target: Path, args) -> None:
    target.unlink(missing_ok=True)
    cmd = [sys.executable, "-m", "kinfuse", "--quiet", "fuse", *inputs, "-e", str(ext), "-o",
           str(target), *args]
    # run from elsewhere: `python -m` puts the working directory first on the path, which
    # would make a checkout there win over PYTHONPATH
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=target.parent)
    if done.returncode:
        raise SystemExit(f"{' '.join(cmd)}: exit {done.returncode}\n{done.stderr[-2000:]}")


def _frames(path: Path):
    with open(path, "rb") as f:
        header = orjson.loads(f.readline())
        return header, [orjson.loads(line) for line in f]


def compare_file(a: Path, b: Path) -> str | None:
    """None if they agree (within the tolerances), else what differs first."""
    if a.read_bytes() == b.read_bytes():
        return None
    if a.suffix == ".mcap":
        return _compare_mcap(a, b)
    ha, fa = _frames(a)
    hb, fb = _frames(b)
    if ha != hb:
        return f"headers differ: {json.dumps(ha)[:200]} vs {json.dumps(hb)[:200]}"
    if len(fa) != len(fb):
        return f"{len(fa)} frames vs {len(fb)}"
    for n, (x, y) in enumerate(zip(fa, fb, strict=True)):
        why = compare_frame(x, y)
        if why:
            return f"frame {n} (t={x.get('timestamp_usec')}): {why}"
    return None


def compare_frame(x: dict, y: dict) -> str | None:
    if x.keys() != y.keys():
        return f"keys {sorted(x)} vs {sorted(y)}"
    if len(x.get("bodies", [])) != len(y.get("bodies", [])):
        return "a different number of people"
    for k in x:
        if k == "bodies":
            continue
        if x[k] != y[k]:
            return f"{k}: {x[k]!r} vs {y[k]!r}"
    for p, q in zip(x.get("bodies", []), y.get("bodies", []), strict=True):
        if p.keys() != q.keys():
            return f"person keys {sorted(p)} vs {sorted(q)}"
        for k in p:
            if k in ("joint_positions", "joint_orientations"):
                u, v = np.asarray(p[k], float), np.asarray(q[k], float)
                tol = POS_TOL_MM if k == "joint_positions" else QUAT_TOL
                if u.shape != v.shape or not np.all(np.abs(u - v) <= tol + 1e-9):
                    return f"person {p.get('id')}: {k} differ by up to {np.abs(u - v).max()}"
            elif p[k] != q[k]:
                return f"person {p.get('id')}: {k} {p[k]!r} vs {q[k]!r}"
    return None


def _compare_mcap(a: Path, b: Path) -> str | None:
    from mcap.reader import make_reader

    def messages(path):
        with open(path, "rb") as f:
            return [(c.topic, m.log_time, m.data) for _, c, m in
                    make_reader(f).iter_messages(log_time_order=True)]

    def described(path):  # schemas, channels and metadata: what a viewer reads beside them
        with open(path, "rb") as f:
            r = make_reader(f)
            summary = r.get_summary()
            return (sorted((s.name, s.encoding, s.data) for s in summary.schemas.values()),
                    sorted((c.topic, c.message_encoding, sorted(c.metadata.items()))
                           for c in summary.channels.values()),
                    [(m.name, sorted(m.metadata.items())) for m in r.iter_metadata()])

    for what, x, y in zip(("schemas", "channels", "metadata"), described(a), described(b),
                          strict=True):
        if x != y:
            return f"the {what} differ"
    ma, mb = messages(a), messages(b)
    if len(ma) != len(mb):
        return f"{len(ma)} messages vs {len(mb)}"
    for (ta, la, da), (tb, lb, db) in zip(ma, mb, strict=True):
        if (ta, la) != (tb, lb):
            return f"message {ta}@{la} vs {tb}@{lb}"
        if da != db:
            return f"{ta}@{la}: the message differs"
    return None


def compare_dirs(a: Path, b: Path) -> int:
    names = sorted({p.name for p in a.iterdir()} | {p.name for p in b.iterdir()})
    bad = 0
    for name in names:
        pa, pb = a / name, b / name
        if not (pa.exists() and pb.exists()):
            print(f"{name}: only in {'the first' if pa.exists() else 'the second'}")
            bad += 1
            continue
        same_bytes = pa.read_bytes() == pb.read_bytes()
        why = None if same_bytes else compare_file(pa, pb)
        print(f"{name}: {'byte-identical' if same_bytes else why or 'agrees (tolerances)'}")
        bad += why is not None
    print(f"{len(names) - bad} of {len(names)} agree")
    return 1 if bad else 0


if __name__ == "__main__":
    what, *args = sys.argv[1:]
    if what == "scenes":
        make_scenes(Path(args[0]))
    elif what == "fuse":
        fuse_all(Path(args[0]), Path(args[1]))
    elif what == "compare":
        sys.exit(compare_dirs(Path(args[0]), Path(args[1])))
    else:
        raise SystemExit(__doc__)
