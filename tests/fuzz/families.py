"""The fuzz families of issue 26: outputs that name inputs in every spelling, degenerate bodies
and units (in process, like the targets of tests.fuzz.targets), and, as real processes
(tests.fuzz.process), signals at many moments, stalled and closed pipes, endless and huge
inputs. An in-process maker returns (argv, outputs[, allowed exit codes]); a process maker
returns a Spec."""

from __future__ import annotations

import os
import random
import shutil
import signal
from pathlib import Path

import orjson

from kinfuse.errors import KinfuseError
from tests.fuzz.process import Spec
from tests.fuzz.targets import _copy, _s

SIGNALS = [signal.SIGINT, signal.SIGTERM, signal.SIGHUP]


# --- in process ---------------------------------------------------------------------------------

def _spelling(rng: random.Random, target: Path, work: Path) -> str:
    """Another name of `target`: itself, relative, a symlink (or a chain), `..`, a hard link."""
    how = rng.randrange(6)
    if how == 0:
        return str(target)
    if how == 1:
        return os.path.relpath(target, work)  # the case runs in `work`
    if how == 2:
        link = work / f"link{rng.randrange(1000)}"
        link.symlink_to(target)
        if rng.random() < 0.5:
            chain = work / f"chain{rng.randrange(1000)}"
            chain.symlink_to(link)
            return str(chain)
        return str(link)
    if how == 3:
        (work / "sub").mkdir(exist_ok=True)
        return str(work / "sub" / ".." / os.path.relpath(target, work))
    if how == 4 and target.is_file() and target.stat().st_dev == work.stat().st_dev:
        hard = work / f"hard{rng.randrange(1000)}"
        os.link(target, hard)
        return str(hard)
    return str(Path(os.path.dirname(target)) / "." / target.name)


def same_file(rng: random.Random, base: dict, work: Path):
    """An output that is one of the command's inputs, however spelt: refused, exit 2, inputs
    unchanged (the runner hashes them)."""
    d = work / "session"
    shutil.copytree(base["session_dir"], d)
    s0, s1 = d / "sensor0.bodies.jsonl", d / "sensor1.bodies.jsonl"
    ext = d / "truth" / "extrinsics.json"
    area = work / "area.json"
    area.write_bytes(b'{"polygon_mm": [[-9000, -9000], [9000, -9000], [9000, 9000]]}')
    fused = _copy(base, "fused_jsonl", work)
    poses = _copy(base, "manual", work)
    how = rng.randrange(8)
    if how == 7:
        return _s("export", fused, "--to", rng.choice(["csv", "c3d"]), "-o",
                  _spelling(rng, fused, work)), [], (2,)
    if how == 0:
        target = rng.choice([s0, s1, ext, area])
        out = _spelling(rng, target, work)
        return _s("fuse", s0, s1, "-e", ext, "--area", area, "-o", out), [], (2,)
    if how == 1:
        target = rng.choice([s0, s1])
        out, other = _spelling(rng, target, work), str(work / "e.json")
        opts = ["-o", out, "--report", str(work / "c.png")] if rng.random() < 0.5 else \
            ["-o", other, "--report", out]
        return _s("calibrate", s0, s1, "--method", "skeleton", *opts), [], (2,)
    if how == 2:
        target = rng.choice([d / "session.json", s0, d / "truth" / "people.jsonl", ext])
        return _s("calibrate", d, "-o", _spelling(rng, target, work)), [], (2,)
    if how == 3:
        target = rng.choice([s0, fused])
        return _s("inspect", s0, fused, "--plot", _spelling(rng, target, work)), [], (2,)
    if how == 4:
        target = rng.choice([d / "truth" / "people.jsonl", d / "session.json"])
        return _s("inspect", fused, "--truth", d, "--plot", _spelling(rng, target, work)), [], (2,)
    if how == 5:
        return _s("calibrate", poses, "--method", "manual", "-o",
                  _spelling(rng, poses, work)), [], (2,)
    mkv = _copy(base, "mkv", work, "sensor0.mkv")
    return _s("record", "-o", _spelling(rng, work, work), "--force", mkv), [], (2,)


def _edit_bodies(rng: random.Random, src: Path, dst: Path) -> None:
    """Some bodies degenerate: every joint at one point (the origin, -0.0, anywhere), NaN,
    on a line, or one joint far out."""
    lines = src.read_bytes().splitlines(keepends=True)
    out = [lines[0]]
    share = rng.choice([0.02, 0.2, 1.0])
    kind = rng.randrange(6)
    point = rng.choice([[-0.0, -0.0, -0.0], [0, 0, 0], [1e5, -1e5, 3e5], [1, 2, 3]])
    for line in lines[1:]:
        rec = orjson.loads(line)
        for b in rec.get("bodies", []):
            if rng.random() >= share:
                continue
            j = b["joint_positions"]
            if kind == 0:
                b["joint_positions"] = [point] * len(j)
            elif kind == 1:
                b["joint_positions"] = [[None, None, None]] * len(j)
            elif kind == 2:
                b["joint_positions"] = [[float(i), 0.0, 0.0] for i in range(len(j))]
            elif kind == 3:
                b["joint_positions"] = [p if i else [9e5, 9e5, 9e5] for i, p in enumerate(j)]
            elif kind == 4:
                b["joint_confidences"] = [0] * len(j)
            else:
                b["joint_positions"] = [point] * len(j)
                b["joint_orientations"] = [[0.0, 0.0, 0.0, 0.0]] * len(j)
        out.append(orjson.dumps(rec) + b"\n")
    dst.write_bytes(b"".join(out))


def degenerate_bodies(rng: random.Random, base: dict, work: Path):
    s0 = work / "sensor0.bodies.jsonl"
    _edit_bodies(rng, base["s0"], s0)
    s1 = _copy(base, "s1", work)
    if rng.random() < 0.3:
        _edit_bodies(rng, base["s1"], s1)
    how = rng.randrange(4)
    if how == 0:
        out = work / "e.json"
        return _s("calibrate", s0, s1, "--method", rng.choice(["skeleton", "skeleton-average"]),
                  "-o", out), [out]
    if how == 1:
        out = work / rng.choice(["f.jsonl", "f.mcap"])
        return _s("fuse", s0, s1, "-e", base["extrinsics"], "-o", out,
                  *(["--matcher", "paper"] if rng.random() < 0.3 else [])), [out]
    if how == 2:
        return _s("inspect", s0, "--plot", work / "p.png"), [work / "p.png"]
    return _s("inspect", s0, s1, "--json"), []


UNITS = ["mm", "cm", "m", "", None, 5, 1000, "M", "MM", "in", "ft", "mm ", "µm", ["mm"],
         {"u": "mm"}, True]


def units(rng: random.Random, base: dict, work: Path):
    doc = orjson.loads(base["extrinsics"].read_bytes())
    u = rng.choice(UNITS)
    if rng.random() < 0.1:
        doc.pop("world", None)
    else:
        doc.setdefault("world", {})["units"] = u
    scale = {"m": 1e-3, "cm": 0.1}.get(u, 1.0) if isinstance(u, str) else 1.0
    for s in doc["sensors"].values():
        for row in s["sensor_to_world"][:3]:
            row[3] *= scale
    ext = work / "extrinsics.json"
    ext.write_bytes(orjson.dumps(doc))
    known = "world" not in doc or u in ("mm", "cm", "m")
    expect = (0,) if known else (2,)
    if rng.random() < 0.3:
        return _s("inspect", ext), [], expect
    out = work / rng.choice(["f.jsonl", "f.mcap"])
    return _s("fuse", base["s0"], base["s1"], "-e", ext, "-o", out), [out], expect


IN_PROCESS = {f.__name__: f for f in (same_file, degenerate_bodies, units)}


# --- as processes -------------------------------------------------------------------------------

def _command(rng: random.Random, base: dict, work: Path) -> tuple[list[str], list[Path]]:
    """A command that works for a few seconds: its outputs in `work`."""
    how = rng.randrange(7)
    if how == 6:
        return _s("batch", base["sample"], "-o", work / "study", "--calibrate", "skeleton"), []
    if how == 0:
        out = work / rng.choice(["f.jsonl", "f.mcap"])
        return _s("fuse", base["l0"], base["l1"], "-e", base["extrinsics"], "-o", out), [out]
    if how == 1:
        out = work / "e.json"
        return _s("calibrate", base["l0"], base["l1"], "--method", "skeleton", "-o", out,
                  "--report", work / "c.png"), [out, work / "c.png"]
    if how == 2:
        out = work / "e.json"
        return _s("calibrate", base["sample"], "-o", out), [out]  # planes: open3d's import
    if how == 3:
        return _s("inspect", base["l0"], base["l1"], "--plot", work / "p.png"), [work / "p.png"]
    if how == 4:
        return _s("record", "--device", "sim", "-s", "3", "--no-depth", "-o", work / "rec"), []
    return _s("fuse", base["l0"], base["l1"], "-e", base["extrinsics"]), []  # to stdout


def signal_moments(rng: random.Random, base: dict, work: Path) -> Spec:
    """One signal at a moment from kinfuse's first line of code (imports included) to well
    into the work; sometimes a second one soon after."""
    argv, outputs = _command(rng, base, work)
    sig = rng.choice(SIGNALS)
    at = rng.choice([rng.uniform(0.0, 0.6), rng.uniform(0.0, 5.0)])  # (issue 21.5: 5 s)
    sigs = [(at, sig)]
    if rng.random() < 0.3:
        sigs.append((at + rng.uniform(0.05, 0.8), signal.SIGINT))
    return Spec(argv, outputs, signals=sigs)


def pipes(rng: random.Random, base: dict, work: Path) -> Spec:
    """A stdout whose reader stops reading (then a signal) or goes away after a few bytes."""
    how = rng.randrange(3)
    if how == 0:
        argv = _s("fuse", base["l0"], base["l1"], "-e", base["extrinsics"], "--lookahead",
                  rng.choice(["0", "3"]))
    elif how == 1:
        argv = _s("inspect", base["l0"], base["l1"], base["fused_jsonl"], "--json")
    else:  # the piped input is a stream too
        argv = _s("fuse", "-", base["l1"], "-e", base["extrinsics"])
    stdin = base["l0"] if "-" in argv else None
    if rng.random() < 0.5:
        sig = rng.choice(SIGNALS)
        return Spec(argv, stdin=stdin, stdout="stall",
                    signals=[(rng.uniform(1.0, 5.0), sig)] + (
                        [(5.5, signal.SIGINT)] if rng.random() < 0.3 else []))
    return Spec(argv, stdin=stdin, stdout=f"close:{rng.choice([0, 1, 100, 5000, 70000])}")


def endless(rng: random.Random, base: dict, work: Path) -> Spec:
    """/dev/zero, a sparse file of GBs, many sensors, a huge poses file, an endless line, in
    every slot a command reads."""
    source = rng.randrange(4)
    if source == 0:
        bad = Path("/dev/zero")
    elif source == 1:
        bad = work / "sparse.json"
        with open(bad, "wb") as f:
            f.truncate(3 << 30)  # 3 GiB of zeros that take no disk
    elif source == 2:
        bad = work / "long.jsonl"
        with open(bad, "wb") as f:  # a body stream header, then one endless line
            f.write(base["s0"].read_bytes().split(b"\n", 1)[0] + b"\n")
            f.truncate(2 << 30)
    else:
        bad = work / "many.json"
        n = rng.choice([1002, 3000, 100_000])
        pose = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
        if rng.random() < 0.5:
            bad.write_bytes(orjson.dumps({"kinfuse": "extrinsics", "version": 1, "sensors": {
                f"k{i}": {"sensor_to_world": pose} for i in range(n)}}))
        else:
            bad.write_bytes(orjson.dumps({"sensors": {f"k{i}": {"position_mm": [i * 100, 0, 0]}
                                                      for i in range(n)}}))
    slot = rng.randrange(6)
    out = work / "out.jsonl"
    if slot == 0:
        argv = _s("fuse", base["s0"], base["s1"], "-e", bad, "-o", out)
    elif slot == 1:
        argv = _s("fuse", base["s0"], base["s1"], "-e", base["extrinsics"], "--area", bad, "-o",
                  out)
    elif slot == 2:
        argv = _s("calibrate", bad, "--method", "manual", "-o", out)
    elif slot == 3:
        argv = _s("inspect", bad)
    elif slot == 4:
        argv = _s("fuse", bad, base["s1"], "-e", base["extrinsics"], "-o", out)
    else:
        d = work / "session"
        shutil.copytree(base["session_dir"], d)
        victim = d / rng.choice(["session.json", "truth/people.jsonl", "sensor0.bodies.jsonl"])
        victim.unlink()
        victim.symlink_to(bad)
        argv = rng.choice([_s("inspect", d), _s("inspect", base["fused_jsonl"], "--truth", d),
                           _s("calibrate", d, "--method", "skeleton", "-o", out)])
    return Spec(argv, [out], time_bound_s=60.0)


PROCESSES = {f.__name__: f for f in (signal_moments, pipes, endless)}


# --- the live wire's decoders (in process, no network) --------------------------------------------

def wire(rng: random.Random, base: dict, work: Path) -> None:
    """A header message and frame messages as a publisher sends them (kinfuse.transport.wire),
    mutated, with and without every optional part (the attachment, a header's host/publisher/
    start, a frame's orientations and confidences): every decoder either returns or raises a
    KinfuseError (the live fuser counts it as a bad message). The live fuser's handling of a
    frame without an attachment is the live tests' (tests/test_live*.py)."""
    from kinfuse.transport import wire as w
    from tests.fuzz.harness import mutate

    lines = base["s0"].read_bytes().splitlines()
    header = orjson.loads(lines[0])
    if rng.random() < 0.5:
        payload = w.header_payload(header, "pc1", "p" * rng.randrange(40), "2026-12-25T00:00:00Z")
    else:  # another program's header: no host, publisher or start
        payload = orjson.dumps(header)
    if rng.random() < 0.5:
        payload = mutate(rng, payload)
    key = rng.choice(["kinfuse/lab/sensor0/header", "kinfuse/x/header", ""])
    try:
        _, info = w.parse_header(key, payload)
    except KinfuseError:
        return
    decoder = w.FrameDecoder(info, key)
    for line in rng.sample(lines[1:], min(6, len(lines) - 1)):
        rec = orjson.loads(line)
        if rng.random() < 0.3:
            for b in rec.get("bodies", []):
                for optional in ("joint_orientations", "joint_confidences"):
                    if rng.random() < 0.5:
                        b.pop(optional, None)
        frame = orjson.dumps(rec)
        if rng.random() < 0.5:
            frame = mutate(rng, frame)
        att = rng.choice([None, b"", w.attachment("p1", 123), b"{}", b"[]", b"\xff",
                          b'{"publisher": 5, "sent_usec": "x"}', mutate(rng, w.attachment("p", 1))])
        w.parse_attachment(att)
        try:
            decoder.decode(frame)
        except KinfuseError:
            continue


FUNCTIONS = {f.__name__: f for f in (wire,)}
