"""`kinfuse export`: every format read back by its own field's reader equals the fused people.

CSV through Python's csv module, TRC through OpenSim's TRCFileAdapter (where the opensim wheel
installs) and a strict parser of the published layout, C3D through ezc3d, BVH through bvhio's
hierarchy and forward kinematics and through a plain reading of the file with the BVH
convention (Euler ZXY intrinsic, offsets in the parent's frame), as Blender's importer reads it.
A synthetic fused file has people entering, leaving and coming back; sample_data's fused people
hold the BVH skeleton to the issue's bar (median <= 15 mm, p95 <= 50 mm on the main joints).
"""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from kinfuse.errors import OutputError
from kinfuse.io.fused import FusedFrame, FusedJsonlWriter, FusedMcapWriter, FusedReader
from kinfuse.skeleton import K4ABT32

ROOT = Path(__file__).resolve().parents[1]
NAMES = K4ABT32.joint_names
J = len(NAMES)
LISTED = ("PELVIS", "SPINE_CHEST", "NECK", "HEAD", "SHOULDER_LEFT", "ELBOW_LEFT", "WRIST_LEFT",
          "HIP_LEFT", "KNEE_LEFT", "ANKLE_LEFT", "SHOULDER_RIGHT", "ELBOW_RIGHT", "WRIST_RIGHT",
          "HIP_RIGHT", "KNEE_RIGHT", "ANKLE_RIGHT")
PERIOD = 33_333
# who is in which frame: 1 from the start, away for frames 30-39; 2 enters at 10; 4 at 50
PRESENT = {1: set(range(0, 30)) | set(range(40, 60)), 2: set(range(10, 60)), 4: set(range(50, 60))}


def _skeleton(pid: int, k: int, rng) -> np.ndarray:
    base = np.zeros((J, 3))
    for j in range(1, J):  # a chain of 80 mm bones that wanders per joint
        base[j] = base[K4ABT32.parents[j]] + rng.normal(0, 50, 3) + [0, 0, 80]
    return base + [1000.0 * pid + 5.0 * k, 200.0 * pid, 900.0]


def _frames():
    rng = np.random.default_rng(7)
    for k in range(60):
        ids = [pid for pid in sorted(PRESENT) if k in PRESENT[pid]]
        pos = np.array([_skeleton(pid, k, rng) for pid in ids]).reshape(-1, J, 3)
        conf = rng.integers(0, 4, (len(ids), J)).astype(np.uint8)
        quat = np.tile([1.0, 0, 0, 0], (len(ids), J, 1))
        yield FusedFrame(1_000_000 + k * PERIOD + int(rng.integers(-300, 300)),
                         np.array(ids, np.int64), pos, quat, conf,
                         [[("a", pid, False)] for pid in ids], np.zeros(len(ids), bool),
                         np.zeros(len(ids), bool))


@pytest.fixture(scope="module")
def fused(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("fused") / "fused.jsonl"
    w = FusedJsonlWriter(path, K4ABT32, ["a"], world={"up": "+z"})
    for f in _frames():
        w.write(f)
    w.commit()
    return path


@pytest.fixture(scope="module")
def truth(fused) -> dict:
    """(time_usec, id) -> (positions, confidences) as the fused file reads back."""
    out = {}
    with FusedReader(fused) as r:
        for f in r:
            for i, pid in enumerate(f.ids.tolist()):
                out[(f.timestamp_usec, pid)] = (f.positions_mm[i], f.confidence[i])
    return out


def _export(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "kinfuse", "export", *map(str, args)],
                          capture_output=True, text=True, cwd=ROOT,
                          env=dict(os.environ, PYTHONPATH=str(ROOT)))


def _in_process(*args):
    from typer.testing import CliRunner

    from kinfuse.cli.app import app

    return CliRunner().invoke(app, ["export", *map(str, args)])


def test_csv_long_reads_back_as_the_fused_people(fused, truth, tmp_path):
    out = tmp_path / "people.csv"
    r = _in_process(fused, "--to", "csv", "-o", out)
    assert r.exit_code == 0, r.output
    with open(out, newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["time_usec", "id", "joint", "x_mm", "y_mm", "z_mm", "confidence"]
    assert len(rows) - 1 == len(truth) * J  # no rows where a person was not seen
    for row in rows[1:]:
        pos, conf = truth[(int(row[0]), int(row[1]))]
        j = NAMES.index(row[2])
        assert np.abs(np.array(row[3:6], float) - pos[j]).max() <= 0.051
        assert int(row[6]) == conf[j]
    keys = [(int(r[0]), int(r[1]), NAMES.index(r[2])) for r in rows[1:]]
    assert keys == sorted(keys)


def test_csv_wide_has_one_row_per_frame_and_person(fused, truth, tmp_path):
    out = tmp_path / "wide.csv"
    assert _in_process(fused, "--to", "csv", "--wide", "-o", out).exit_code == 0
    with open(out, newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(truth)
    for row in rows:
        pos, conf = truth[(int(row["time_usec"]), int(row["id"]))]
        got = np.array([[float(row[f"{n}_{c}_mm"]) for c in "xyz"] for n in NAMES])
        assert np.abs(got - pos).max() <= 0.051
        assert [int(row[f"{n}_confidence"]) for n in NAMES] == conf.tolist()


def _parse_trc(path: Path):
    """A strict reading of the TRC layout OpenSim documents (tab-separated header of 5 lines,
    a blank line, then Frame#, Time and X Y Z per marker, empty cells for missing markers)."""
    lines = path.read_text().split("\n")
    assert lines[0].split("\t")[:3] == ["PathFileType", "4", "(X/Y/Z)"]
    keys, values = lines[1].split("\t"), lines[2].split("\t")
    assert keys == ["DataRate", "CameraRate", "NumFrames", "NumMarkers", "Units",
                    "OrigDataRate", "OrigDataStartFrame", "OrigNumFrames"]
    header = dict(zip(keys, values, strict=True))
    n, m = int(header["NumFrames"]), int(header["NumMarkers"])
    names = lines[3].split("\t")
    assert names[:2] == ["Frame#", "Time"]
    markers = [names[2 + 3 * i] for i in range(m)]
    assert all(c == "" for i in range(m) for c in names[3 + 3 * i:5 + 3 * i])
    coords = lines[4].split("\t")
    assert coords[2:] == [f"{a}{i}" for i in range(1, m + 1) for a in "XYZ"]
    assert lines[5] == ""
    data = [line.removesuffix("\t").split("\t") for line in lines[6:] if line]
    assert len(data) == n
    frame = np.array([int(d[0]) for d in data])
    time_s = np.array([float(d[1]) for d in data])
    xyz = np.array([[float(c) if c else np.nan for c in d[2:]] for d in data]).reshape(n, m, 3)
    assert all(len(d) == 2 + 3 * m for d in data)
    return header, markers, frame, time_s, xyz


def test_trc_per_person_time_since_their_first_frame_and_gaps_empty(fused, truth, tmp_path):
    out = tmp_path / "markers"
    assert _in_process(fused, "--to", "trc", "-o", out).exit_code == 0
    assert sorted(p.name for p in out.iterdir()) == ["person-1.trc", "person-2.trc",
                                                      "person-4.trc"]
    times = sorted({t for t, _ in truth})
    for pid, present in PRESENT.items():
        header, markers, frame, time_s, xyz = _parse_trc(out / f"person-{pid}.trc")
        assert markers == list(NAMES) and header["Units"] == "mm"
        first, last = min(present), max(present)
        assert len(frame) == last - first + 1 and frame[0] == 1
        assert time_s[0] == 0.0
        for row, k in enumerate(range(first, last + 1)):
            assert time_s[row] == pytest.approx((times[k] - times[first]) / 1e6, abs=1e-6)
            if k in present:
                assert np.abs(xyz[row] - truth[(times[k], pid)][0]).max() <= 0.0006
            else:
                assert np.isnan(xyz[row]).all()


def test_trc_reads_back_through_opensim(fused, truth, tmp_path):
    osim = pytest.importorskip("opensim", reason="OpenSim's wheel (TRCFileAdapter) not installed")
    out = tmp_path / "markers"
    assert _in_process(fused, "--to", "trc", "-o", out).exit_code == 0
    table = osim.TimeSeriesTableVec3(str(out / "person-1.trc"))  # TRCFileAdapter underneath
    assert list(table.getColumnLabels()) == list(NAMES)
    assert table.getTableMetaDataAsString("Units") == "mm"
    times = sorted({t for t, _ in truth})
    col = table.getDependentColumn("WRIST_LEFT")
    got = np.array([[col[i][a] for a in range(3)] for i in range(table.getNumRows())])
    assert table.getNumRows() == 60
    for k in range(60):
        if k in PRESENT[1]:
            want = truth[(times[k], 1)][0][NAMES.index("WRIST_LEFT")]
            assert np.abs(got[k] - want).max() <= 0.0006
        else:
            assert np.isnan(got[k]).all()


def test_c3d_reads_back_through_ezc3d(fused, truth, tmp_path):
    ezc3d = pytest.importorskip("ezc3d")
    out = tmp_path / "people.c3d"
    assert _in_process(fused, "--to", "c3d", "-o", out).exit_code == 0
    c = ezc3d.c3d(str(out))
    labels = c["parameters"]["POINT"]["LABELS"]["value"]
    assert labels == [f"{pid}:{n}" for pid in (1, 2, 4) for n in NAMES]
    assert c["parameters"]["POINT"]["UNITS"]["value"] == ["mm"]
    # the file's own rate: its median frame interval (the synthetic frames jitter by 0.3 ms)
    assert c["parameters"]["POINT"]["RATE"]["value"][0] == pytest.approx(1e6 / PERIOD, rel=1e-2)
    points = c["data"]["points"]
    residuals = c["data"]["meta_points"]["residuals"][0]
    assert points.shape == (4, 3 * J, 60)  # frame 0 at the first fused frame
    times = sorted({t for t, _ in truth})
    for i, pid in enumerate((1, 2, 4)):
        for k in range(60):
            cols = slice(i * J, (i + 1) * J)
            if k in PRESENT[pid]:
                pos, conf = truth[(times[k], pid)]
                assert np.abs(points[:3, cols, k].T - pos).max() <= 1e-3
                assert (4 - residuals[cols, k]).tolist() == conf.tolist()
            else:
                assert np.isnan(points[:3, cols, k]).all() and (residuals[cols, k] < 0).all()


def test_mcap_input_exports_the_same_as_jsonl(fused, tmp_path):
    mcap = tmp_path / "fused.mcap"
    w = FusedMcapWriter(mcap, K4ABT32, ["a"], {"a": np.eye(4)}, world={"up": "+z"})
    with FusedReader(fused) as r:
        for f in r:
            w.write(f)
    w.commit()
    for src, name in ((fused, "a.csv"), (mcap, "b.csv")):
        assert _in_process(src, "--to", "csv", "-o", tmp_path / name).exit_code == 0
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()


def test_rate_resamples_linearly_and_never_across_a_gap(fused, truth, tmp_path):
    out = tmp_path / "r.csv"
    assert _in_process(fused, "--to", "csv", "--wide", "--rate", "60", "-o", out).exit_code == 0
    with open(out, newline="") as f:
        rows = list(csv.DictReader(f))
    times = sorted({t for t, _ in truth})
    by_id = {}
    for row in rows:
        by_id.setdefault(int(row["id"]), []).append(row)
    t1 = np.array([int(r["time_usec"]) for r in by_id[1]])
    # person 1 is away between frames 29 and 40: no tick in there
    assert not np.any((t1 > times[29]) & (t1 < times[40]))
    assert np.all(np.diff(t1[t1 < times[29]]) == pytest.approx(1e6 / 60, abs=1))
    for row in by_id[2][:40]:
        t = int(row["time_usec"])
        k = np.searchsorted(times, t, side="right") - 1
        a, b = truth[(times[k], 2)][0], truth[(times[min(k + 1, 59)], 2)][0]
        w = 0 if k == 59 else (t - times[k]) / (times[k + 1] - times[k])
        got = np.array([float(row[f"PELVIS_{c}_mm"]) for c in "xyz"])
        assert np.abs(got - ((1 - w) * a[0] + w * b[0])).max() <= 0.051


@pytest.fixture(scope="module")
def sample_fused(tmp_path_factory) -> Path:
    """sample_data fused with the simulator's true extrinsics (no calibration needed)."""
    from kinfuse.fuse import fuse_streams

    out = tmp_path_factory.mktemp("sample") / "fused.jsonl"
    fuse_streams(sorted(str(p) for p in (ROOT / "sample_data").glob("*.bodies.jsonl")),
                 ROOT / "sample_data" / "truth" / "extrinsics.json", out)
    return out


def _bvh_by_convention(path: Path) -> tuple[list[str], np.ndarray]:
    """Joint names and world positions (frames, joints, 3) from the BVH text alone: each joint
    at its parent's position + parent's rotation applied to its OFFSET, rotations Rz Rx Ry
    (the channel order) composed down the hierarchy, the root translated by its position
    channels."""
    tokens = path.read_text().split()
    names, parents, offsets, channels = [], [], [], []
    stack, i, end_site = [], 0, False
    while tokens[i] != "MOTION":
        t = tokens[i]
        if t in ("ROOT", "JOINT"):
            names.append(tokens[i + 1])
            parents.append(stack[-1] if stack else -1)
            i += 2
        elif t == "End":  # End Site: an offset that is no joint
            end_site, i = True, i + 2
        elif t == "{":
            stack.append(None if end_site else len(names) - 1)
            end_site, i = False, i + 1
        elif t == "}":
            stack.pop()
            i += 1
        elif t == "OFFSET":
            if stack[-1] is not None:
                offsets.append([float(x) for x in tokens[i + 1:i + 4]])
            i += 4
        elif t == "CHANNELS":
            n = int(tokens[i + 1])
            channels.append(tokens[i + 2:i + 2 + n])
            i += 2 + n
        else:
            i += 1
    i += 1
    assert tokens[i] == "Frames:"
    n_frames = int(tokens[i + 1])
    assert tokens[i + 2:i + 4] == ["Frame", "Time:"]
    values = np.array(tokens[i + 5:], float).reshape(n_frames, -1)

    def rot(axis, deg):
        a = np.radians(deg)
        c, s = np.cos(a), np.sin(a)
        return {"X": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
                "Y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
                "Z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[axis]

    out = np.zeros((n_frames, len(names), 3))
    for f in range(n_frames):
        col, G = 0, [None] * len(names)
        for j in range(len(names)):
            R, pos = np.eye(3), np.array(offsets[j])
            for ch in channels[j]:
                v = values[f, col]
                col += 1
                if ch.endswith("position"):
                    pos["XYZ".index(ch[0])] = v
                else:
                    R = R @ rot(ch[0], v)
            p = parents[j]
            if p < 0:
                G[j], out[f, j] = R, pos
            else:
                G[j], out[f, j] = G[p] @ R, out[f, p] + G[p] @ np.array(offsets[j])
    return names, out


def _listed_errors(err: np.ndarray) -> np.ndarray:
    return err[:, [NAMES.index(n) for n in LISTED]]


def test_bvh_forward_kinematics_reproduce_the_fused_joints(sample_fused, tmp_path):
    bvhio = pytest.importorskip("bvhio")
    from kinfuse.bridges import tracks

    out = tmp_path / "anim"
    r = _in_process(sample_fused, "--to", "bvh", "-o", out)
    assert r.exit_code == 0, r.output
    grid = tracks.load(sample_fused)
    errs, own = [], []
    for pid, person in grid.people.items():
        path = out / f"person-{pid}.bvh"
        root = bvhio.readAsHierarchy(str(path))
        joints = {j.Name: j for j, _, _ in root.layout()}
        assert set(LISTED) <= set(joints)
        n = len(person.ticks)  # one frame per grid frame the person is in: gaps skipped
        assert bvhio.readAsBvh(str(path)).FrameCount == n
        for f in range(0, n, 3):
            root.loadPose(f, recursive=True)
            got = np.array([list(joints[name].PositionWorld) for name in NAMES])
            errs.append(np.linalg.norm(got - person.positions_mm[f], axis=1))
        names, world = _bvh_by_convention(path)
        assert sorted(names) == sorted(NAMES)
        world = world[:, [names.index(n) for n in NAMES]]
        own.append(np.linalg.norm(world - person.positions_mm, axis=2))
    for e in (np.array(errs), np.concatenate(own)):
        listed = _listed_errors(e)
        assert np.median(listed) <= 15.0 and np.percentile(listed, 95) <= 50.0
        # the root is where fusion put it (to bvhio's float32)
        assert e[:, NAMES.index("PELVIS")].max() <= 0.01


@pytest.mark.parametrize("fmt,name", [("csv", "x.csv"), ("c3d", "x.c3d"), ("trc", "dir"),
                                      ("bvh", "dir")])
def test_a_file_without_people_is_one_line_exit_2_and_nothing_written(tmp_path, fmt, name):
    empty = tmp_path / "empty.jsonl"
    w = FusedJsonlWriter(empty, K4ABT32, ["a"])
    for k in range(5):
        w.write(FusedFrame(k * PERIOD, np.zeros(0, np.int64), np.zeros((0, J, 3)),
                           np.zeros((0, J, 4)), np.zeros((0, J), np.uint8), [], np.zeros(0, bool),
                           np.zeros(0, bool)))
    w.commit()
    r = _export(empty, "--to", fmt, "-o", tmp_path / name)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "no people" in r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty.jsonl"]


def test_unknown_person_and_unwritable_paths_are_exit_2(fused, tmp_path):
    before = sorted(p.name for p in tmp_path.iterdir())
    for args, says in ((("--to", "csv", "-o", tmp_path / "a.csv", "--person", "3"), "--person 3"),
                       (("--to", "c3d", "-o", tmp_path / "no" / "a.c3d"), "does not exist"),
                       (("--to", "bvh", "-o", tmp_path / "no" / "deeper"), "does not exist"),
                       (("--to", "csv", "-o", tmp_path), "directory"),
                       (("--to", "xls", "-o", tmp_path / "a.xls"), "--to")):
        r = _export(fused, *args)
        assert r.returncode == 2, (args, r.stderr)
        assert says in r.stderr and r.stderr.strip().count("\n") == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_a_failed_per_person_export_leaves_no_directory(fused, tmp_path, monkeypatch):
    """The per-person files appear together or not at all (a writer failing at the second)."""
    from kinfuse.bridges import export, trc

    calls = []

    def failing(grid, person, path, name):
        calls.append(name)
        if len(calls) == 2:
            raise OSError(28, "No space left on device")
        return real(grid, person, path, name)

    real = trc.write_trc
    monkeypatch.setattr(trc, "write_trc", failing)
    with pytest.raises(OutputError, match="No space left"):
        export.export(fused, "trc", str(tmp_path / "markers"))
    assert list(tmp_path.iterdir()) == []
